"""A sweep across lab machines: Linux network namespaces as the router, sweep and worker hosts.

The router's namespace holds a bridge on the private subnet 10.207.<n>.0/24; a sweep host
and two worker hosts are wired to it by veth pairs. Host w1 runs two
``nsres worker --follow --mode client --connect tcp/ROUTER:7447``; host w2 runs a router of
its own joined to the central one (``nsres router --connect tcp/ROUTER:7447 --listen
tcp/127.0.0.1:7447``) and one following worker on it, on loopback. The workers start
before the sweep and are never restarted; the sweep host runs
``nsres sweep --connect tcp/ROUTER:7447`` over 2 seeds × 2 novelty kinds (knn, lid) of a
tiny CartPole config, so every run's archive and master come from the sweep host, one run
after the other, and every episode is played on the worker hosts. The same sweep runs at
the same time on one machine (``nsres sweep`` without ``--connect``, in this namespace).

Checked: both sweeps run all four runs; every run's metrics, timing columns aside, are
identical on the lab and on one machine; every worker served a run, none joined one run
twice, one served several, moving from one to the next by itself, and every run had a
worker; all are still up when the sweep ends; a worker's resident memory does not grow from
run to run (rough: at most RSS_GROWTH_MB between its second and last join). Not every worker
joins every run: a run plays in about a second, and a worker looks for runs once a second,
so the other two can finish one before the third sees it (as CI once showed).

Then one lab run is rewound to an earlier checkpoint and the lab sweep is run again: it
skips the finished runs, resumes that one with the same following workers, and ends with
the same metrics. Needs root and iproute2 with ``ip netns``; skips without them.
"""

from __future__ import annotations

import csv
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.storage.checkpoint import load_checkpoint
from common.storage.runfiles import RunFiles
from tests.support.budgets import tiny_sweep
from tests.support.cluster import deterministic
from tests.support.netns import Lab, lab_of, start_in
from tests.support.processes import ProcessGroup, nsres
from tests.support.tiers import needs_root
from tests.support.waiting import wait_for

PORT = 7447

WORKERS = {"w1": 2, "w2": 1}
"""Following worker processes per worker host."""

HOST_ROUTER = "w2"
"""The worker host whose workers reach the central router through a router of its own."""

LOCAL = f"tcp/127.0.0.1:{PORT}"
"""Where that host router listens for its workers."""

SEEDS = (2, 3)
"""Seeds whose runs' best checkpoints come before and at the end (KNN seed 2's is generation
1, so the test has a run to rewind; in-process runs of this config)."""

SWEEP = tiny_sweep("lab", "knn,lid", ",".join(map(str, SEEDS)))
"""The sweep of both runs: 2 seeds × 2 novelty kinds of a tiny CartPole config."""

RUNS = [f"lab-{kind}-k10-s{seed}" for kind in ("knn", "lid") for seed in SEEDS]
"""The sweep's run ids, in order."""

RSS_GROWTH_MB = 40.0
"""Most a worker's resident memory may grow between its second and its last join."""


HOSTS = ("sweep", *WORKERS)
"""The sweep host, then the worker hosts."""


@pytest.fixture
@needs_root
def lab() -> Iterator[Lab]:
    """Fresh namespaces on a private /24, removed at teardown even on failure."""
    with lab_of("sw", 207, HOSTS) as made:
        yield made


def metrics(out: Path, run: str) -> list[dict[str, str]]:
    """A run's metrics.csv rows, read without nsres code."""
    with open(out / run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def statuses(out: Path) -> list[str]:
    """The status column of the sweep's summary."""
    with open(out / "lab-sweep.csv", newline="") as f:
        return [row["status"] for row in csv.DictReader(f)]


def joins(log: str) -> list[tuple[str, float]]:
    """(run, resident MB) of every run a worker joined, in order."""
    found = re.findall(r"joining run (\S+) \(.*; rss (\d+) MB\)", log)
    return [(run, float(mb)) for run, mb in found]


def rewind(out: Path) -> str:
    """Make a finished run look interrupted: an earlier checkpoint and the rows before it.
    The run is the first whose best checkpoint came before its last generation; its id."""
    for run in RUNS:
        folder = out / run
        best, _ = load_checkpoint(folder / "checkpoints" / "best.pt")
        if best.generation < 3:
            shutil.copy(folder / "checkpoints" / "best.pt", folder / "checkpoints" / "latest.pt")
            RunFiles(folder).truncate_metrics(best.generation)
            return run
    raise AssertionError("every run's best checkpoint is its last: nothing to rewind")


def test_a_sweep_across_lab_machines_equals_the_sweep_on_one_machine(
    lab: Lab, tmp_path: Path
) -> None:
    procs = ProcessGroup(tmp_path / "logs")
    lab_out, local_out = tmp_path / "lab", tmp_path / "local"
    endpoint = f"tcp/{lab.bridge_addr}:{PORT}"
    client = ["--mode", "client", "--connect", endpoint]
    workers = [f"{host}-{i}" for host, count in WORKERS.items() for i in range(count)]

    def start(name: str, ns: str, argv: list[str]) -> None:
        start_in(procs, name, ns, argv)

    def lab_sweep(name: str) -> None:
        argv = nsres("sweep", "--connect", endpoint, "--mode", "client", *SWEEP,
                     "--out-dir", str(lab_out))  # fmt: skip
        start(name, lab.ns("sweep"), argv)

    try:
        start("router", lab.bridge_ns, nsres("router", "--listen", endpoint))
        procs.wait_log("router", "router listening", 30)
        start("host-router", lab.ns(HOST_ROUTER),
              nsres("router", "--connect", endpoint, "--listen", LOCAL))  # fmt: skip
        procs.wait_log("host-router", "connected to router", 30)
        for worker in workers:
            host = worker.split("-")[0]
            via = ["--mode", "client", "--connect", LOCAL] if host == HOST_ROUTER else client
            start(worker, lab.ns(host), nsres("worker", "--follow", *via,
                                                 "--worker-id", worker))  # fmt: skip
        procs.start("local", nsres("sweep", *SWEEP, "--workers", "1", "--out-dir",
                                   str(local_out)))  # fmt: skip
        lab_sweep("sweep")
        assert procs.wait_exit("sweep", 240) == 0, procs.tails()
        assert procs.wait_exit("local", 240) == 0, procs.tails()
        for worker in workers:
            assert procs.procs[worker].poll() is None, procs.tails()  # following: still up
        assert statuses(lab_out) == statuses(local_out) == ["ran"] * 4
        for run in RUNS:
            assert [int(r["generation"]) for r in metrics(lab_out, run)] == [0, 1, 2]
            assert deterministic(metrics(lab_out, run)) == deterministic(metrics(local_out, run))
        assert deterministic(metrics(lab_out, RUNS[0])) != deterministic(metrics(lab_out, RUNS[2]))
        seen = {worker: joins(procs.log(worker)) for worker in workers}
        for worker, its in seen.items():
            assert its and len({r for r, _ in its}) == len(its), (worker, its)
            assert len(its) < 2 or its[-1][1] <= its[1][1] + RSS_GROWTH_MB, (worker, its)
        assert max(len(its) for its in seen.values()) >= 2, seen  # moved on by itself
        assert {r for its in seen.values() for r, _ in its} == set(RUNS), seen

        before = {run: deterministic(metrics(lab_out, run)) for run in RUNS}
        rewound = rewind(lab_out)
        lab_sweep("sweep-again")
        assert procs.wait_exit("sweep-again", 120) == 0, procs.tails()
        assert statuses(lab_out) == ["resumed" if r == rewound else "done" for r in RUNS]
        assert {run: deterministic(metrics(lab_out, run)) for run in RUNS} == before
        wait_for(lambda: any(joins(procs.log(w))[-1][0] == rewound for w in workers), 10,
                 "a following worker to have rejoined the resumed run")  # fmt: skip
    finally:
        procs.stop_all()
    for worker in workers:
        assert procs.procs[worker].returncode == 0, procs.tails()
        assert "connected to router" in procs.log(worker), procs.tails()
