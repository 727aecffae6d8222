"""Real processes on a real zenoh router on loopback: fixtures for the service tests.

Every service runs as its own OS process (``python -m services.cli ...``, started by
:mod:`services.processes` as ``nsres run`` starts them) connected in client mode to a
router process on a free loopback port, exactly as on lab machines.  Waiting is on events
(files, log lines, bus messages) with bounded timeouts, never sleeps.
"""

from __future__ import annotations

import re
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import bus
from common.config import Config, load_config
from common.storage.checkpoint import load_checkpoint
from common.storage.runfiles import METRIC_FIELDS, RunFiles
from services.processes import cli_argv, loopback_endpoint, spawn, stop

TIMING_FIELDS = {"wall_s", "dropped_results", "reassigned_tasks", "verify_mismatches"}
"""Metric columns that may differ between runs of one config and seed."""

TINY_ATARI = {
    "env.id": "Frostbite",
    "env.timestep_limit": 60,
    "strategy.population": 8,
    "strategy.noise_table_size": 2_000_000,
    "run.generations": 2,
    "run.seed": 7,
}


def wait_for(predicate: Callable[[], object], timeout: float, what: str) -> object:
    """Poll predicate until it returns something truthy; fail naming what was awaited."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class Cluster:
    """A router plus any number of nsres service processes, with logs in tmp."""

    def __init__(self, root: Path, config: Config, endpoint: str | None = None) -> None:
        self.root, self.config = root, config
        self.endpoint = endpoint or loopback_endpoint()
        self.logs = root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.preset = root / "preset.toml"
        from common.storage.runfiles import to_toml

        self.preset.write_text(to_toml(config.to_dict()))
        self.procs: dict[str, subprocess.Popen] = {}
        self.files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
        if endpoint is None:  # otherwise share another cluster's router
            self.start("router", "router", "--listen", self.endpoint, client=False)
            self.wait_log("router", "router listening", 30)

    def start(self, name: str, command: str, *args: str, client: bool = True) -> subprocess.Popen:
        """Start one service process, logging to logs/<name>.log."""
        argv = cli_argv(command, *args, connect=self.endpoint if client else None)
        return self.spawn(name, argv)

    def spawn(
        self, name: str, argv: list[str], env: dict[str, str] | None = None
    ) -> subprocess.Popen:
        """Start any process, logging to logs/<name>.log, stopped with the cluster."""
        self.procs[name] = spawn(argv, self.logs / f"{name}.log", env=env)
        return self.procs[name]

    def master(self, *extra: str, name: str = "master") -> subprocess.Popen:
        """The master of this cluster's config."""
        return self.start(name, "master", "--preset", str(self.preset), "--no-progress", *extra)

    def archive(self, name: str = "archive") -> subprocess.Popen:
        """The archive service, storing under the run's out_dir."""
        run = self.config.run
        return self.start(name, "archive", "--run", run.run_id, "--data-dir", run.out_dir)

    def worker(self, name: str, *extra: str) -> subprocess.Popen:
        """One worker with a fixed id (its name)."""
        return self.start(name, "worker", "--worker-id", name, *extra)

    def session(self, **settings: object) -> zenoh.Session:
        """A client session of this test on the cluster's router (``settings``: "a/b": value)."""
        conf = bus.zenoh_config("client", [self.endpoint], settings=settings)
        return bus.open_session(conf, "test")

    def log(self, name: str) -> str:
        """Everything a process has logged so far."""
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait_log(self, name: str, pattern: str, timeout: float = 60.0) -> re.Match:
        """Wait until a process's log matches pattern."""
        return wait_for(
            lambda: re.search(pattern, self.log(name)),
            timeout,
            f"{pattern!r} in {name}.log:\n{self.log(name)[-3000:]}",
        )

    def wait_exit(self, name: str, timeout: float = 180.0) -> int:
        """Wait for a process to exit; fail with its log if it does not in time."""
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{name} still running after {timeout} s:\n{self.log(name)[-3000:]}"
            ) from None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Signal a process and reap it."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
        proc.wait(30)

    def close(self) -> None:
        """Stop everything still running (SIGTERM, then SIGKILL)."""
        stop(list(self.procs.values()), timeout=10.0)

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


def tiny_config(tmp_path: Path, run_id: str, **overrides: object) -> Config:
    """The tiny Atari config with its run folder in tmp_path."""
    values = {
        **TINY_ATARI,
        "run.run_id": run_id,
        "run.out_dir": str(tmp_path / "runs"),
        **{k.replace("__", "."): v for k, v in overrides.items()},
    }
    return load_config("quickstart", values)


@pytest.fixture
def cluster_factory(tmp_path: Path) -> Iterator[Callable[..., Cluster]]:
    """Make clusters (each with its own router) that are torn down after the test."""
    clusters: list[Cluster] = []

    def make(run_id: str, router_of: Cluster | None = None, **overrides: object) -> Cluster:
        root = tmp_path / run_id
        endpoint = router_of.endpoint if router_of else None
        cluster = Cluster(root, tiny_config(root, run_id, **overrides), endpoint)
        clusters.append(cluster)
        return cluster

    yield make
    for cluster in clusters:
        cluster.close()


@pytest.fixture(scope="session")
def reference_runs() -> Callable[[Config], tuple[list[dict[str, str]], list[np.ndarray]]]:
    """In-process runs (common.local.run_local), memoised per config: the ground truth."""
    cache: dict[str, tuple[list[dict[str, str]], list[np.ndarray]]] = {}

    def run(config: Config) -> tuple[list[dict[str, str]], list[np.ndarray]]:
        from common.local import run_local
        from common.storage.runfiles import _cell

        key = repr(
            {k: v for k, v in config.to_dict().items() if k != "run"}
            | {"seed": config.run.seed, "gens": config.run.generations}
        )
        if key not in cache:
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
            cache[key] = (rows, [p.theta for p in state.parents])
        return cache[key]

    return run
