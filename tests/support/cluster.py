"""A router plus nsres service processes on loopback, and the check of a run against the
in-process run of its config.

Every service runs as its own OS process connected in client mode to a router process on a
free loopback port, exactly as on lab machines.  The ground truth of a run is
``common.local.run_local`` of the same config: same metrics (timings aside), same final θ.
"""

from __future__ import annotations

import signal
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from common import bus, wire
from common.config import Config
from common.storage.checkpoint import load_checkpoint
from common.storage.runfiles import METRIC_FIELDS, RunFiles, to_toml
from services.processes import cli_argv, loopback_endpoint
from tests.support.processes import ProcessGroup

TIMING_FIELDS = {"wall_s", "dropped_results", "reassigned_tasks", "verify_mismatches"}
"""Metric columns that may differ between runs of one config and seed."""

Reference = tuple[list[dict[str, str]], list[np.ndarray]]
"""An in-process run: its deterministic metrics rows and the final θ of every parent."""


class Cluster(ProcessGroup):
    """A router plus any number of nsres service processes of one run, with logs in root."""

    def __init__(self, root: Path, config: Config, endpoint: str | None = None) -> None:
        super().__init__(root / "logs")
        self.root, self.config = root, config
        self.endpoint = endpoint or loopback_endpoint()
        self.preset = root / "preset.toml"
        self.preset.write_text(to_toml(config.to_dict()))
        self.files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
        if endpoint is None:  # otherwise share another cluster's router
            self.service("router", "router", "--listen", self.endpoint, client=False)
            self.wait_log("router", "router listening", 30)

    def service(self, name: str, command: str, *args: str, client: bool = True) -> subprocess.Popen:
        """Start one nsres command as process ``name`` (a client of the cluster's router)."""
        return self.start(name, cli_argv(command, *args, connect=self.endpoint if client else None))

    def master(self, *extra: str, name: str = "master") -> subprocess.Popen:
        """The master of this cluster's config."""
        return self.service(name, "master", "--preset", str(self.preset), "--no-progress", *extra)

    def archive(self, *extra: str, name: str = "archive") -> subprocess.Popen:
        """The archive service, storing under the run's out_dir."""
        run = self.config.run
        args = ("--run", run.run_id, "--data-dir", run.out_dir, *extra)
        return self.service(name, "archive", *args)

    def worker(self, name: str, *extra: str) -> subprocess.Popen:
        """One worker with a fixed id (its name)."""
        return self.service(name, "worker", "--worker-id", name, *extra)

    def session(self, **settings: object) -> zenoh.Session:
        """A client session of this test on the cluster's router (``settings``: "a/b": value)."""
        conf = bus.zenoh_config("client", [self.endpoint], settings=settings)
        return bus.open_session(conf, "test")

    def metrics(self) -> list[dict[str, str]]:
        """The run's metrics rows."""
        return self.files.read_metrics()

    def final_thetas(self) -> list[np.ndarray]:
        """θ of every parent in the latest checkpoint."""
        state, _ = load_checkpoint(self.files.latest)
        return [p.theta for p in state.parents]


def deterministic(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """Metric rows without the columns that may legitimately differ between runs."""
    return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows]


def reference_run(config: Config) -> Reference:
    """The in-process run of ``config`` (``common.local.run_local``): the ground truth."""
    from common.local import run_local
    from common.storage.runfiles import _cell

    rows: list[dict[str, str]] = []

    def record(_state: object, metrics: dict) -> None:
        rows.append(
            {
                k: str(_cell(metrics[k]))
                for k in METRIC_FIELDS
                if k in metrics and k not in TIMING_FIELDS
            }
        )

    state = run_local(config, record)
    return rows, [p.theta for p in state.parents]


def assert_matches_reference(
    cluster: Cluster, reference_runs: Callable[[Config], Reference]
) -> None:
    """Same metrics (timings aside) and the same final θ as the in-process run."""
    rows, thetas = reference_runs(cluster.config)
    assert deterministic(cluster.metrics()) == rows
    for ours, theirs in zip(cluster.final_thetas(), thetas, strict=True):
        np.testing.assert_array_equal(ours, theirs)


class ResultWatch:
    """Calls back on every Result a worker publishes (the test's own zenoh session)."""

    def __init__(self, cluster: Cluster, on_result: Callable[[wire.Result], object]) -> None:
        self.session = cluster.session()
        key = wire.results_key(cluster.config.run.run_id)

        def handler(sample: zenoh.Sample) -> None:
            try:
                result = wire.Result.from_bytes(sample.payload.to_bytes())
            except wire.WireError:
                return  # the garbage test's own bad payloads
            on_result(result)

        self.sub = self.session.declare_subscriber(key, handler)

    def close(self) -> None:
        """Close the test's session (and its subscription)."""
        self.session.close()


def stall_at(
    cluster: Cluster, generation: int = 1, worker: str = "w0"
) -> tuple[threading.Event, Callable[[wire.Result], None]]:
    """A ResultWatch callback that kills the run's only worker (kill -9) at its first result
    of ``generation``, so the run waits, its master still there; and the event it sets."""
    stalled = threading.Event()

    def stall(result: wire.Result) -> None:
        if result.generation >= generation and not stalled.is_set():
            cluster.kill(worker, signal.SIGKILL)
            stalled.set()

    return stalled, stall
