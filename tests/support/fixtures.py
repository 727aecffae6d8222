"""The fixtures every test folder may use (loaded by ``tests/conftest.py`` as a plugin).

- ``sessions``: two linked peer sessions on loopback, closed at teardown;
- ``router_endpoint``: an in-process zenoh router on loopback (threads, no process);
- ``run``: a run id unique to the test;
- ``no_nsres_environment``: no NSRES_* variable reaches the code under test;
- ``cluster_factory`` (``process``): routers and nsres services as processes;
- ``reference_runs``: the in-process runs that clusters are compared with, memoised.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from common import wire
from common.config import Config
from common.storage.noisefile import CACHE_ENV
from tests.support.budgets import tiny_config
from tests.support.bus import linked_sessions, loopback_router
from tests.support.cluster import Cluster, Reference, reference_run
from tests.support.tiers import starts_processes


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(listener, connector) peer sessions linked over loopback TCP."""
    with linked_sessions() as pair:
        yield pair


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    """The loopback endpoint of a zenoh router in this process (threads, no process)."""
    with loopback_router() as endpoint:
        yield endpoint


@pytest.fixture
def run(request: pytest.FixtureRequest) -> str:
    """A run id unique to the test."""
    return wire.safe_id(request.node.name)[:64].replace(".", "-")


@pytest.fixture
def no_nsres_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """A developer's NSRES_* variables (NSRES_CONNECT above all) must not reach the parser
    (the test session's noise table folder stays: tests/conftest.py)."""
    for key in [k for k in os.environ if k.startswith("NSRES_") and k != CACHE_ENV]:
        monkeypatch.delenv(key)


@pytest.fixture
@starts_processes
def cluster_factory(tmp_path: Path) -> Iterator[Callable[..., Cluster]]:
    """Make clusters (each with its own router unless ``router_of`` another) of the tiny
    config with dotted ``overrides``; every process is stopped after the test."""
    clusters: list[Cluster] = []

    def make(run_id: str, router_of: Cluster | None = None, **overrides: object) -> Cluster:
        root = tmp_path / run_id
        endpoint = router_of.endpoint if router_of else None
        cluster = Cluster(root, tiny_config(root, run_id, **overrides), endpoint)
        clusters.append(cluster)
        return cluster

    yield make
    for cluster in reversed(clusters):  # a later cluster may use an earlier one's router
        cluster.stop_all()


@pytest.fixture(scope="session")
def reference_runs() -> Callable[[Config], Reference]:
    """In-process runs (:func:`~tests.support.cluster.reference_run`), memoised per config
    (its run folder aside): the ground truth a cluster's run must equal."""
    cache: dict[str, Reference] = {}

    def run(config: Config) -> Reference:
        key = repr(
            {k: v for k, v in config.to_dict().items() if k != "run"}
            | {"seed": config.run.seed, "gens": config.run.generations}
        )
        if key not in cache:
            cache[key] = reference_run(config)
        return cache[key]

    return run
