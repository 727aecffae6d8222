"""Shared fixtures (small configs for CartPole and Frostbite, one Frostbite reference batch,
and those of :mod:`tests.support.fixtures`), the tiers, and the guard that keeps them honest.

Tiers (``pytest_collection_modifyitems``): a test is ``process`` when a fixture it uses
starts processes (:func:`tests.support.tiers.starts_processes`) or its module or itself is
marked so (``pytestmark = pytest.mark.process``), never because of its folder; ``root``
when it needs root (network namespaces); ``learning`` when it is a whole experiment that
checks learning.  ``pytest -m "not process and not learning"`` is then the fast loop; CI
runs everything.  Outside the ``process`` tier, starting a process fails the test
(:class:`tests.support.tiers.ProcessGuard`).

tests/common/ has no ``__init__.py`` on purpose: with one, pytest would import it as the
package ``common`` and shadow the library under test.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

pytest.register_assert_rewrite("tests.support")

from common.config import Config, load_config  # noqa: E402
from common.episodes.setup import reference_batch  # noqa: E402
from common.storage.noisefile import CACHE_ENV  # noqa: E402
from common.version import git_commit  # noqa: E402
from tests.support.tiers import ProcessGuard, fixture_marks  # noqa: E402

pytest_plugins = ["tests.support.fixtures"]

GUARD = ProcessGuard()
"""Starting a process fails a test outside the process tier (see :class:`ProcessGuard`)."""

NOISE_CACHE = tempfile.mkdtemp(prefix="nsres-test-noise-")
"""The noise table files of this test process and the services it starts (set before any
test, so nothing goes into the user's ~/.cache/nsres); removed at the end."""
os.environ[CACHE_ENV] = NOISE_CACHE


def pytest_configure(config: pytest.Config) -> None:
    """Ask once, before the guard, what libraries ask a subprocess and then cache; then
    install the guard.

    Every run folder records the git commit (``git_commit`` is cached), scikit-learn's
    joblib counts the physical cores with ``lscpu`` once, and matplotlib lists the fonts
    with ``fc-list`` the first time it loads on a machine (then caches them): an in-process
    run, a KNN compared with scikit-learn or a figure must not count as starting a process.
    """
    git_commit()
    with contextlib.suppress(ImportError):
        from joblib import cpu_count

        cpu_count(only_physical_cores=True)
    with contextlib.suppress(ImportError):  # its first import on a machine runs fc-list
        import matplotlib.font_manager  # noqa: F401
    GUARD.install()


def pytest_unconfigure(config: pytest.Config) -> None:
    """Put the real process functions back; remove the noise tables' folder."""
    GUARD.uninstall()
    shutil.rmtree(NOISE_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Give every test the marks of the fixtures it uses (``process``, ``root``); the
    ``process`` tests of one module are one xdist group, so they run in order on one worker
    and share its module-scoped fixtures, while two modules run side by side and the rest
    fill the gaps (``-n 2 --dist loadgroup``, pyproject.toml; docs/testing.md)."""
    for item in items:
        for mark in sorted(fixture_marks(item)):
            item.add_marker(mark)
        if item.get_closest_marker("process"):
            module = item.nodeid.split("::", 1)[0]
            item.add_marker(pytest.mark.xdist_group(f"process:{module}"))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Any:
    """While a test outside the process tier runs (setup and teardown included), starting
    a process fails it: the guard names the test and the mark it lacks."""
    GUARD.running(None if item.get_closest_marker("process") else item.nodeid)
    try:
        return (yield)
    finally:
        GUARD.running(None)


@pytest.fixture(autouse=True)
def _root_logging_restored() -> Any:
    """The root logger's handlers and level as they were before the test. ``cli.main`` in
    this process installs a handler on the sys.stderr of that moment, pytest's capture of
    this test; left in place, a later log line (a bus thread's "lost peer") is written to
    that closed file, and logging prints a "Logging error" traceback into the run."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in root.handlers:
        if handler not in handlers:
            handler.close()
    root.handlers[:], root.level = handlers, level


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
