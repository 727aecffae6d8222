"""The θ broadcast across hosts: a router per host, in Linux network namespaces.

Every job carries the parent's θ (about 4 MB for the published network).  With every worker
a client of one router, that router sends θ once per *worker* over the network; with a
router per host (``nsres router --connect tcp/CENTRAL:7447 --listen tcp/127.0.0.1:7447``)
and the workers of that host its clients on loopback, θ crosses the network once per *host*.

The test builds a central namespace holding a bridge on the private subnet 10.211.<n>.0/24,
one namespace for the master and the archive, and two "host" namespaces, each wired to the
bridge by a veth pair.  The same tiny CartPole run, with a policy large enough that θ is
about 1 MB, runs twice on the same config and seed:

1. a router per host: each host namespace runs ``nsres router --connect`` to the central
   router and its workers connect to it on loopback inside the namespace;
2. one router: the same workers connect straight to the central router.

Both complete with identical deterministic metrics.  A probe in the central namespace
subscribes to the jobs (their size on the wire is θ's encoded size) and samples the
byte counters of each host's veth (``/sys/class/net/<veth>/statistics``); over the jobs
of the later generations each host link must receive at most 1.1 × the Job's encoded
size per job with host routers, and at least 0.9 × (workers on that host) × that size with
one router.  It needs root and iproute2, and skips without them.

The module doubles as the probe: ``python test_host_routers.py probe ...``.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import json
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.support.budgets import CARTPOLE
from tests.support.netns import Lab, lab_of, start_in
from tests.support.processes import REPO, ProcessGroup, nsres
from tests.support.tiers import needs_root

PORT = 7447
LOCAL = f"tcp/127.0.0.1:{PORT}"
"""Where a host router listens for the workers of its host, and where they connect."""

WORKERS = {"h1": 3, "h2": 4}
"""Worker processes per host namespace."""

GENERATIONS = 8
"""Generations of each topology's run: jobs from generation 1 on are counted (at least 4)."""

CONFIG = [
    *CARTPOLE,
    "--set", "policy.hidden=[512,512]",  # 266,242 parameters: θ is 1.07 MB
    "--set", "strategy.noise_table_size=400000",
    "--set", f"run.generations={GENERATIONS}",
    "--set", "run.seed=5",
]  # fmt: skip
"""The run of both topologies: tiny CartPole, with a θ large enough to dominate the links."""

LIMIT = 1.1
"""Most bytes a host link may receive per job with host routers, in Job sizes."""

QUIET_S = 0.04
"""A link is settled after a job once no more than QUIET_BYTES crossed it for this long."""

QUIET_BYTES = 16 * 1024

FIRST_GENERATION = 1
"""Bytes are counted from this generation on, and from JOINED_S after the last worker came."""

JOINED_S = 0.5
"""A worker fetches the current job (its θ) once as it joins: counting starts this long after."""


# ---------------------------------------------------------------------------- the probe


def probe(argv: Sequence[str]) -> int:
    """Print the jobs of a run and the byte counters of some links, as JSON lines.

    Runs inside the central namespace: ``/sys/class/net`` there holds the bridge ports.
    Lines: ``{"kind": "job", "t", "job_id", "generation", "phase", "bytes", "encoded",
    "params"}`` (``bytes``: the payload on the wire, ``encoded``: the same Job encoded again
    by common.wire), ``{"kind": "alive", "t", "id"}`` for each worker that joins, and
    ``{"kind": "sample", "t", "c": {link: [tx_bytes, rx_bytes]}}`` every ``--period`` s.
    """
    from common import wire
    from common.bus import open_session, zenoh_config_from_args

    parser = argparse.ArgumentParser(prog="probe")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--links", nargs="+", required=True)
    parser.add_argument("--period", type=float, default=0.005)
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    lock = threading.Lock()

    def emit(kind: str, **fields: Any) -> None:
        with lock:
            print(json.dumps({"kind": kind, "t": time.monotonic(), **fields}), flush=False)

    def on_job(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        job = wire.decode(payload)
        assert isinstance(job, wire.Job)
        emit("job", job_id=job.job_id, generation=job.generation, phase=str(job.phase),
             bytes=len(payload), encoded=len(job.to_bytes()),
             params=int(job.theta.size))  # fmt: skip

    def on_alive(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            emit("alive", id=str(sample.key_expr).rsplit("/", 1)[-1])

    files = {
        link: [os.open(f"/sys/class/net/{link}/statistics/{d}_bytes", os.O_RDONLY)
               for d in ("tx", "rx")]
        for link in args.links
    }  # fmt: skip
    zargs = argparse.Namespace(connect=[args.connect], listen=None, mode="client", cfg=[],
                               zenoh_config=None, router_timeout=None)  # fmt: skip
    with open_session(zenoh_config_from_args(zargs), "probe") as session:
        session.declare_subscriber(wire.job_key(args.run), on_job)
        session.liveliness().declare_subscriber(
            wire.alive_role_key(args.run, "worker"), on_alive, history=True
        )
        print("probe ready", flush=True)
        next_flush = time.monotonic() + 0.5
        while not stop.wait(args.period):
            counts = {link: [int(os.pread(fd, 32, 0)) for fd in fds] for link, fds in files.items()}
            emit("sample", c=counts)
            if time.monotonic() >= next_flush:
                with lock:
                    sys.stdout.flush()
                next_flush = time.monotonic() + 0.5
    with lock:
        sys.stdout.flush()
    return 0


@dataclass(frozen=True)
class JobSeen:
    """One job as the probe received it."""

    t: float
    job_id: int
    generation: int
    phase: str
    size: int  # bytes of the Job on the wire (the zenoh payload)
    encoded: int  # bytes of the same Job encoded again by common.wire
    params: int


@dataclass(frozen=True)
class Timeline:
    """What the probe saw: jobs, workers' arrivals, and byte counters over time."""

    jobs: list[JobSeen]
    alive: dict[str, float]
    times: list[float]
    into: dict[str, list[int]]  # bytes sent by the central side of each link: into its host
    out_of: dict[str, list[int]]  # bytes received from the host

    @classmethod
    def parse(cls, text: str) -> Timeline:
        """Read the probe's JSON lines."""
        jobs: list[JobSeen] = []
        alive: dict[str, float] = {}
        times: list[float] = []
        into: dict[str, list[int]] = {}
        out_of: dict[str, list[int]] = {}
        for line in text.splitlines():
            if not line.startswith("{"):
                continue
            item = json.loads(line)
            if item["kind"] == "job":
                fields = {k: item[k] for k in JobSeen.__dataclass_fields__ if k != "size"}
                jobs.append(JobSeen(size=item["bytes"], **fields))
            elif item["kind"] == "alive":
                alive.setdefault(item["id"], item["t"])
            else:
                times.append(item["t"])
                for link, (tx, rx) in item["c"].items():
                    into.setdefault(link, []).append(tx)
                    out_of.setdefault(link, []).append(rx)
        return cls(sorted(jobs, key=lambda j: j.t), alive, times, into, out_of)

    def settled_after(self, job: JobSeen, before: float) -> int | None:
        """The first sample at least 2 x QUIET_S after the job arrived once no link moved
        more than QUIET_BYTES for QUIET_S; None if none comes before ``before``."""
        counters = [*self.into.values(), *self.out_of.values()]
        first = bisect.bisect_left(self.times, job.t + 2 * QUIET_S)
        for i in range(first, len(self.times)):
            if self.times[i] >= before:
                return None
            lo = bisect.bisect_right(self.times, self.times[i] - QUIET_S) - 1
            if max(c[i] - c[lo] for c in counters) <= QUIET_BYTES:
                return i
        return None


@dataclass(frozen=True)
class Count:
    """Bytes into each host link over whole jobs."""

    jobs: list[JobSeen]
    into: dict[str, int]
    out_of: dict[str, int]
    span_s: float

    @property
    def job_bytes(self) -> int:
        """Sum of the counted jobs' sizes on the wire."""
        return sum(j.size for j in self.jobs)

    def ratio(self, link: str) -> float:
        """Bytes into the link over the bytes of the jobs."""
        return self.into[link] / self.job_bytes


def count_jobs(timeline: Timeline, workers: int) -> Count:
    """Bytes per link between the settle points of the first and the last settled job
    once every worker has joined; every job published in between is counted."""
    assert len(timeline.alive) == workers, f"the probe saw workers {sorted(timeline.alive)}"
    joined = max(timeline.alive.values()) + JOINED_S
    jobs = timeline.jobs
    settled: list[tuple[int, int]] = []  # (index in jobs, sample index)
    for k, job in enumerate(jobs):
        if job.generation < FIRST_GENERATION or job.t < joined:
            continue
        before = jobs[k + 1].t if k + 1 < len(jobs) else float("inf")
        at = timeline.settled_after(job, before)
        if at is not None:
            settled.append((k, at))
    assert len(settled) >= 2, f"fewer than two jobs settled: {settled} of {jobs}"
    (k0, s0), (k1, s1) = settled[0], settled[-1]
    counted = jobs[k0 + 1 : k1 + 1]
    return Count(
        jobs=counted,
        into={link: c[s1] - c[s0] for link, c in timeline.into.items()},
        out_of={link: c[s1] - c[s0] for link, c in timeline.out_of.items()},
        span_s=timeline.times[s1] - timeline.times[s0],
    )


# ---------------------------------------------------------------------------- the lab


HOSTS = ("lab", *WORKERS)
"""The master and archive's host, then the worker hosts."""


@pytest.fixture
@needs_root
def lab() -> Iterator[Lab]:
    """Fresh namespaces on a private /24, removed at teardown even on failure."""
    with lab_of("hr", 211, HOSTS) as made:
        yield made


# ---------------------------------------------------------------------------- one run


@dataclass(frozen=True)
class Outcome:
    """What one run left: its metrics and what the probe saw."""

    rows: list[dict[str, str]]
    timeline: Timeline


ZID = re.compile(r"zenoh session ([0-9a-f]+) open")
CONNECTED = re.compile(r"connected to router ([0-9a-f]+)")


def zid_of(procs: ProcessGroup, name: str) -> str:
    """The zenoh id of a process's session, from its log."""
    return procs.wait_log(name, ZID.pattern, 30).group(1)


def run_once(lab: Lab, tmp: Path, run: str, host_routers: bool) -> Outcome:
    """One run of CONFIG on the lab, with a router per host or one router for all."""
    procs = ProcessGroup(tmp / run / "logs")
    out = tmp / run / "runs"
    central = f"tcp/{lab.bridge_addr}:{PORT}"
    links = [lab.link(name) for name in HOSTS]

    def start(name: str, ns: str, argv: list[str]) -> None:
        start_in(procs, name, ns, argv)

    try:
        start("router", lab.bridge_ns, nsres("router", "--listen", central))
        central_zid = zid_of(procs, "router")
        probe_argv = ["env", f"PYTHONPATH={REPO}", sys.executable, __file__, "probe",
                      "--connect", central, "--run", run, "--links", *links]  # fmt: skip
        start("probe", lab.bridge_ns, probe_argv)
        procs.wait_log("probe", "probe ready", 30)
        expect: dict[str, str] = {}  # worker -> zid of the router it must use
        for host, count in WORKERS.items():
            ns, endpoint, zid = lab.ns(host), central, central_zid
            if host_routers:
                router = f"router-{host}"
                start(router, ns, nsres("router", "--connect", central, "--listen", LOCAL))
                procs.wait_log(router, "connected to router", 30)
                zid = zid_of(procs, router)
                endpoint = LOCAL
            for i in range(count):
                worker = f"{host}-w{i}"
                expect[worker] = zid
                start(worker, ns, nsres("worker", "--mode", "client", "--connect", endpoint,
                                        "--run", run, "--worker-id", worker))  # fmt: skip
        for worker in expect:
            procs.wait_log(worker, "connected to router", 60)
        client = ["--mode", "client", "--connect", central]
        start("archive", lab.ns("lab"), nsres("archive", *client, "--run", run,
                                              "--data-dir", str(out)))  # fmt: skip
        start("master", lab.ns("lab"), nsres("master", *client, "--run-id", run, "--out-dir",
                                             str(out), "--no-progress", *CONFIG))  # fmt: skip
        assert procs.wait_exit("master", 240) == 0, procs.tails()
        for worker, zid in expect.items():
            assert procs.wait_exit(worker, 60) == 0, procs.tails()
            assert CONNECTED.findall(procs.log(worker)) == [zid], (worker, procs.tails())
    finally:
        procs.stop_all()
    rows = list(csv.DictReader((out / run / "metrics.csv").open()))
    return Outcome(rows, Timeline.parse(procs.log("probe")))


def report(title: str, count: Count, lab: Lab) -> None:
    """Print the bytes per job on each link."""
    n = len(count.jobs)
    print(
        f"\n{title}: jobs {count.jobs[0].job_id}-{count.jobs[-1].job_id} ({n}) over "
        f"{count.span_s:.2f} s; a Job is {count.job_bytes / n:,.0f} B on the wire"
    )
    for name, workers in WORKERS.items():
        link = lab.link(name)
        print(
            f"  {name} ({workers} workers): into the host {count.into[link] / n:,.0f} B/job "
            f"= {count.ratio(link):.3f} x Job; out {count.out_of[link] / n:,.0f} B/job"
        )
    link = lab.link("lab")
    print(
        f"  lab (master, archive): out {count.out_of[link] / n:,.0f} B/job "
        f"= {count.out_of[link] / count.job_bytes:.3f} x Job"
    )


def test_a_router_per_host_sends_theta_once_per_host(lab: Lab, tmp_path: Path) -> None:
    from tests.support.cluster import deterministic

    hosts = run_once(lab, tmp_path, "hr-hosts", host_routers=True)
    direct = run_once(lab, tmp_path, "hr-direct", host_routers=False)
    assert [int(r["generation"]) for r in hosts.rows] == list(range(GENERATIONS))
    assert deterministic(hosts.rows) == deterministic(direct.rows)

    workers = sum(WORKERS.values())
    by_hosts, by_one = count_jobs(hosts.timeline, workers), count_jobs(direct.timeline, workers)
    for count in (by_hosts, by_one):
        assert all(j.size == j.encoded for j in count.jobs), count.jobs  # common.wire's size
        assert {j.params for j in count.jobs} == {266_242}, count.jobs
        assert len(count.jobs) >= 4, count.jobs
    report("a router per host", by_hosts, lab)
    report("one router", by_one, lab)
    for name, workers_here in WORKERS.items():
        link = lab.link(name)
        assert by_hosts.ratio(link) <= LIMIT, (name, by_hosts)
        assert by_hosts.ratio(link) >= 0.9, (name, by_hosts)  # the jobs were counted whole
        assert by_one.ratio(link) >= 0.9 * workers_here, (name, by_one)


if __name__ == "__main__":
    if sys.argv[1:2] == ["probe"]:
        sys.exit(probe(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} probe --connect ENDPOINT --run RUN --links LINK...")
