"""Two runs at once on one pool of following workers, across Linux network namespaces.

A central router sits in the bridge namespace of a private subnet 10.209.<n>.0/24; a sweep
host and three worker hosts are wired to it (``tests/support/netns.py``). Hosts h1, h2 and
h3 run 2, 3 and 2 ``nsres worker --follow`` (no ``--run``) on the central router, started
before the sweep and never restarted. The sweep host runs ``nsres sweep --connect ...
--parallel 2`` over two seeds of a tiny CartPole config: both runs' masters and archives
(one archive per run) go at once, and the one pool plays both.

Checked: each run's metrics (timings aside) and final θ equal the in-process run of its
config; both runs make progress while the other is live (each run wrote a generation's row
between the first and the last rows of the other: neither waited for the other to end);
every worker served both runs, and each run was played on every host. Then one run is
rewound to an earlier checkpoint and the same parallel sweep is run again: it skips the
other, resumes that one on the same workers, and ends with the same metrics. The workers
leave on SIGTERM with exit code 0. Needs root and iproute2 with ``ip netns``.
"""

from __future__ import annotations

import csv
import re
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.storage.checkpoint import load_checkpoint
from common.storage.runfiles import RunFiles
from tests.support.cluster import deterministic
from tests.support.netns import Lab, lab_of, start_in
from tests.support.processes import ProcessGroup, nsres
from tests.support.tiers import needs_root

PORT = 7447

WORKERS = {"h1": 2, "h2": 3, "h3": 2}
"""Following workers per worker host."""

GENERATIONS = 15
"""Long enough that the two runs overlap whatever the order the pool finds them in (at 5,
the second run found could finish before the first had a row), and seed 0's best
checkpoint is generation 9, so a run can be rewound (in-process runs of this config)."""

SWEEP = [
    "--preset", "quickstart",
    "--set", "env.id=CartPole-v1",
    "--set", "strategy.population=10",
    "--set", "strategy.noise_table_size=100000",
    "--generations", str(GENERATIONS),
    "--seeds", "0,1",
    "--name", "pool",
    "--parallel", "2",
]  # fmt: skip
"""Two seeds of a tiny CartPole config, both at once."""

RUNS = ["pool-k10-s0", "pool-k10-s1"]


@pytest.fixture
@needs_root
def lab() -> Iterator[Lab]:
    """Fresh namespaces on a private /24, removed at teardown even on failure."""
    with lab_of("pl", 209, ("sweep", *WORKERS)) as made:
        yield made


class Rows:
    """When each run's metrics rows first appeared (polled every 20 ms, in a thread)."""

    def __init__(self, out: Path) -> None:
        self.out, self.seen, self.stop = out, {run: [] for run in RUNS}, threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        while not self.stop.wait(0.02):
            for run, times in self.seen.items():
                rows = len(RunFiles(self.out / run).read_metrics())
                times.extend([time.monotonic()] * (rows - len(times)))

    def close(self) -> dict[str, list[float]]:
        """Stop watching; per run, the time each row appeared."""
        self.stop.set()
        self.thread.join(5.0)
        return self.seen


def interleaved(seen: dict[str, list[float]]) -> bool:
    """Whether each run wrote a row strictly between the other's first and last rows."""
    a, b = (seen[run] for run in RUNS)
    return any(a[0] < t < a[-1] for t in b) and any(b[0] < t < b[-1] for t in a)


def statuses(out: Path) -> list[str]:
    """The status column of the sweep's summary."""
    with open(out / "pool-sweep.csv", newline="") as f:
        return [row["status"] for row in csv.DictReader(f)]


def played(log: str) -> dict[str, int]:
    """Episodes a worker played in each run it left."""
    return {run: int(n) for run, n in re.findall(r"run (\S+) ended \(.*?\) after (\d+)", log)}


def rewind(out: Path) -> str:
    """Make a finished run look interrupted (its best checkpoint, from before its last
    generation, as its latest, and only the rows before it); which run."""
    for run in reversed(RUNS):
        best, _ = load_checkpoint(out / run / "checkpoints" / "best.pt")
        if best.generation < GENERATIONS:
            shutil.copy(
                out / run / "checkpoints" / "best.pt", out / run / "checkpoints" / "latest.pt"
            )
            RunFiles(out / run).truncate_metrics(best.generation)
            return run
    raise AssertionError("both runs' best checkpoints are their last: change the seeds")


def test_two_runs_at_once_on_one_pool_each_equal_to_itself_alone(
    lab: Lab, tmp_path: Path, reference_runs
) -> None:
    procs = ProcessGroup(tmp_path / "logs")
    out = tmp_path / "runs"
    endpoint = f"tcp/{lab.bridge_addr}:{PORT}"
    client = ["--mode", "client", "--connect", endpoint]
    workers = [f"{host}-{i}" for host, count in WORKERS.items() for i in range(count)]

    def sweep(name: str) -> None:
        argv = nsres("sweep", *client, *SWEEP, "--out-dir", str(out))
        start_in(procs, name, lab.ns("sweep"), argv)

    try:
        start_in(procs, "router", lab.bridge_ns, nsres("router", "--listen", endpoint))
        procs.wait_log("router", "router listening", 30)
        for worker in workers:
            argv = nsres("worker", "--follow", *client, "--worker-id", worker)
            start_in(procs, worker, lab.ns(worker.split("-")[0]), argv)
        for worker in workers:
            procs.wait_log(worker, r"no run \(any\) on the bus yet", 60)
        rows = Rows(out)
        sweep("sweep")
        code = procs.wait_exit("sweep", 300)
        seen = rows.close()
        assert code == 0, procs.tails()
        assert statuses(out) == ["ran", "ran"]
        assert [len(seen[run]) for run in RUNS] == [GENERATIONS] * 2, seen
        assert interleaved(seen), seen  # neither run waited for the other to finish
        for run in RUNS:
            files = RunFiles(out / run)
            reference, thetas = reference_runs(files.load_config())
            assert deterministic(files.read_metrics()) == reference, run
            state, _ = load_checkpoint(files.latest)
            for ours, alone in zip((p.theta for p in state.parents), thetas, strict=True):
                np.testing.assert_array_equal(ours, alone)
        assert deterministic(RunFiles(out / RUNS[0]).read_metrics()) != deterministic(
            RunFiles(out / RUNS[1]).read_metrics()
        )
        for worker in workers:
            log = procs.log(worker)
            assert sorted(set(re.findall(r"joining run (\S+)", log))) == RUNS, (worker, log)
        for run in RUNS:
            hosts = {w.split("-")[0] for w in workers if played(procs.log(w)).get(run, 0) > 0}
            assert hosts == set(WORKERS), (run, hosts)  # the whole pool played each run

        before = {run: deterministic(RunFiles(out / run).read_metrics()) for run in RUNS}
        rewound = rewind(out)
        sweep("sweep-again")
        assert procs.wait_exit("sweep-again", 180) == 0, procs.tails()
        assert statuses(out) == ["resumed" if run == rewound else "done" for run in RUNS]
        assert {run: deterministic(RunFiles(out / run).read_metrics()) for run in RUNS} == before
        for worker in workers:
            assert procs.procs[worker].poll() is None, procs.tails()  # following: still up
    finally:
        procs.stop_all()
    for worker in workers:
        assert procs.procs[worker].returncode == 0, procs.tails()
        assert re.search(rf"worker {worker} leaves after \d+ episodes", procs.log(worker))
