"""Shared fixtures: small configs for CartPole and Frostbite, and one Frostbite reference batch.

It also sorts the tests into tiers (``pytest_collection_modifyitems``): every test that
starts processes, routers or Docker is marked ``process``, and those that need root also
``root``.  ``pytest -m "not process"`` is then the fast loop; CI runs everything.

tests/common/ has no ``__init__.py`` on purpose: with one, pytest would import it as the
package ``common`` and shadow the library under test.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from common.config import Config, load_config
from common.episodes.setup import reference_batch

IN_PROCESS_MODULES = frozenset(
    {"test_master.py", "test_tools.py", "test_archive_service.py", "test_worker_loop.py"}
)
"""tests/services/ modules that run the services in this process (every other one spawns)."""

PROCESS_FIXTURES = frozenset({"runs", "cluster_factory", "reference_runs"})
"""Fixtures that start real processes (a sweep, a cluster of services)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark ``process`` (spawns processes) and ``root`` (makes network namespaces)."""
    for item in items:
        path = item.path
        spawns = path.parent.name == "services" and path.name not in IN_PROCESS_MODULES
        if spawns or PROCESS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.process)
        if "netns" in path.name:
            item.add_marker(pytest.mark.root)


CARTPOLE = {
    "env.id": "CartPole-v1",
    "env.timestep_limit": 50,
    "policy.hidden": [8],
    "strategy.population": 4,
    "strategy.meta_population": 2,
    "strategy.noise_table_size": 10_000,
    "run.generations": 2,
}
"""A CartPole budget small enough to run a whole experiment in well under a second."""

FROSTBITE = {
    "env.id": "Frostbite",
    "env.timestep_limit": 200,
    "policy.ref_batch_size": 16,
    "strategy.noise_table_size": 2_000_000,
}
"""Frostbite with short episodes and a small VBN reference batch; the table fits the CNN's θ."""


@pytest.fixture
def cartpole_config() -> Callable[..., Config]:
    """A factory: the tiny CartPole config with extra dotted overrides."""

    def make(**overrides: Any) -> Config:
        return load_config(None, {**CARTPOLE, **overrides})

    return make


@pytest.fixture(scope="session")
def frostbite_config() -> Config:
    """The short-episode Frostbite config."""
    return load_config(None, FROSTBITE)


@pytest.fixture(scope="session")
def frostbite_ref_batch(frostbite_config: Config) -> np.ndarray:
    """The run's VBN reference batch for the Frostbite config (shared: do not modify)."""
    return reference_batch(frostbite_config)
