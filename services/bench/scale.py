"""The load rig (``nsres bench --only scale``): how many workers one master and R archive
replicas can feed.

**Master.** One real master process at the paper's settings (Frostbite, population 1,000,
M = 3, the published network; see ``BenchSettings.scale_master``), the probe of
:mod:`services.bench.master`, on a real router with one real archive process, driven by
16, 64 and 256 simulated workers: threads of this process (a few zenoh sessions) that
claim one task at a time, ask the archive for the novelty of a real RAM BC against the
job's snapshot, and publish the result at once, without playing. Each count is one master
run of ``scale_generations`` generations. Figures:

- ``master_ops_per_s_256``: granted claims + accepted results per second of the master's
  waiting for workers, with 256 simulated workers (goal ≥ 2,000/s); also claims/s and
  results/s on their own (``master_claims_per_s_256``, ``master_results_per_s_256``);
- ``master_ops_per_cpu_s_256``: the same ops per CPU-second the master process used while
  it waited (every thread, zenoh's included): what serving them costs it, whatever share of
  the machine's cores it got (goal ≥ 2,000);
- ``master_ops_per_episode_256``: claims (granted or empty) + results per accepted result:
  what one episode costs the master; the simulated workers claim up to
  ``BenchSettings.scale_batch`` tasks at once, the real worker's default ``--batch``;
- ``master_idle_fraction_256``: the fraction of a generation during which a worker that asks
  gets no task: all of it but the train job's time from its publication until its last
  untouched task is granted (the ES update, the evaluation episodes, the archive adds and
  checkpoints, and the end of the train job);
- ``master_generation_256_vs_16``: the master's mean wall time per generation (dispatch,
  collection, ES update, archive, checkpoints) with 256 workers against 16 (goal ≤ 2);
  the notes give every count's time.

**Archive replicas.** Two runs' archives hold the same lineage BCs (:mod:`services.bench.
archive`): one served by one ``nsres archive`` process, the other by two replicas
(``nsres archive --replica a`` and ``b``), each archive process pinned to a core of its own
(``os.sched_setaffinity``: the single archive and replica a on core 0, replica b on core 1).
A stand-in master per run serves the spec and states the archive chain's head, so that the
replicas check their folders and serve. Client threads query them in rounds of
``replica_order`` (ABBA), with many queries in flight, each query encoded once beforehand
(the load generator stays light); the rates are pooled per count:

- ``archive_queries_per_s_1``, ``archive_queries_per_s_2``: novelty queries/s with one
  archive and with two replicas, against one query at a time to the single archive;
- ``archive_replicas_speedup``: the two-replica rate over the one-archive rate (goal ≥ 1.8);
  its notes and its ``--json`` details give each archive process's CPU seconds per query
  answered, the shares and whether the processes were pinned;
- ``archive_replica_share_min``: the share of the two-replica rounds' queries that the
  replica answering fewer answered (goal ≥ 0.4; 0.5 is an even split).

Without ``--replica`` in ``nsres archive`` the replica figures say so instead of a number.

**Two runs on one pool.** ``pool_two_runs_vs_one``, episodes/s of two runs sharing one
pool of simulated following workers against one run on it, is :mod:`services.bench.pool`.

The router and the client threads share this machine's cores (the notes say how many).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.bench.archive import build_archive
from services.bench.harness import (
    FakeWorker,
    JobFeed,
    real_bc,
    service,
    session,
    stop_all,
    wait_exit,
)
from services.bench.master import bench_config, read_probe, start_probe, write_preset
from services.bench.report import BenchSettings, Figure, at_least, at_most, cpu_seconds
from services.processes import router

if TYPE_CHECKING:
    from common.config import Config

log = logging.getLogger("nsres.bench")

WORKERS_PER_SESSION = 32
"""Simulated workers sharing one zenoh session (a few sessions, as a few processes would)."""

RECLAIM_S = 0.5
"""A simulated worker's idle poll, a real worker's ``WorkerSettings.idle_poll_s``. It is
paced as a real worker (``common.protocols.pacing.idle_wait``): a claim sent right after a
result can reach the master before the result does, while the worker still holds its
task, and get nothing; two quick retries follow, then the idle poll. The rig counts the
empty claims (``empty_claims``). Re-claiming every 50 ms instead turned the idling into
thousands of empty claims a generation at 256 workers, which slowed the master more."""

REPLICAS = ("a", "b")
"""Replica names of the two-replica archive."""

UNAVAILABLE = "replicas not available: `nsres archive --help` has no --replica"


# --- the master under load ------------------------------------------------------------------


def _sessions(stack: contextlib.ExitStack, endpoint: str, clients: int) -> list[Any]:
    """Enough client sessions for ``clients`` simulated clients, closed with the stack."""
    count = max(1, math.ceil(clients / WORKERS_PER_SESSION))
    return [stack.enter_context(session(endpoint)) for _ in range(count)]


def _simulated(
    stack: contextlib.ExitStack, endpoint: str, config: Config, workers: int, batch: int
) -> list[FakeWorker]:
    """Simulated workers of the run, started, a job feed per session, each claiming up to
    batch tasks at once; each stops when the master says the run is done."""
    run, k, bc = config.run.run_id, config.novelty.k, real_bc(config.env.timestep_limit)
    sessions = _sessions(stack, endpoint, workers)
    feeds = [JobFeed(own, run, f"sim-feed-{i}") for i, own in enumerate(sessions)]
    for feed in feeds:
        stack.callback(feed.close)
    fakes = [
        FakeWorker(sessions[i % len(sessions)], run, f"sim-{i}", bc, 0.0, query_novelty=True,
                   k=k, feed=feeds[i % len(feeds)], poll_s=RECLAIM_S, batch=batch)
        for i in range(workers)
    ]  # fmt: skip
    for fake in fakes:
        fake.thread.start()
    return fakes


def _master_run(settings: BenchSettings, workers: int) -> dict:
    """One master run with this many simulated workers: its timings, the workers' counts, and
    the CPU seconds the master, the archive and this process used over the run."""
    run = f"bench-scale-{workers}-{os.getpid()}"
    config = bench_config(settings, run, settings.scale_master, settings.scale_generations)
    preset, probe_out = write_preset(settings, config)
    logs, data = preset.parent, str(settings.root / "runs")
    counts: collections.Counter[str] = collections.Counter()
    start, bench_cpu = time.monotonic(), time.process_time()
    with router() as endpoint, contextlib.ExitStack() as stack:
        archive = service("archive", endpoint, ["--run", run, "--data-dir", data], logs / "a.log")
        master = start_probe(endpoint, preset, probe_out, logs / "master.log")
        stack.callback(stop_all, [master, archive])
        fakes = _simulated(stack, endpoint, config, workers, settings.scale_batch)
        try:
            what = f"the load rig's master ({workers} workers)"
            wait_exit(master, 900, what, logs / "master.log")
        finally:
            archive_cpu = cpu_seconds(archive.pid)
            for fake in fakes:
                fake.close()
                counts.update(fake.counts)
    cpu = {"archive_cpu_s": archive_cpu, "bench_cpu_s": time.process_time() - bench_cpu}
    cpu |= {"run_s": time.monotonic() - start, "cores": float(os.cpu_count() or 1)}
    probe = read_probe(probe_out)
    population, batch = config.strategy.population, settings.scale_batch
    return probe | {"counts": counts, "population": population, "batch": batch, "cpu": cpu}


def _rates(result: dict) -> dict[str, float]:
    """Claims/s, results/s and generation time of one master run (init jobs left out), the
    same ops per CPU-second of the master's waiting, ops per episode, the idle fraction, and
    the master's CPU seconds per generation (from the second on) and ops per CPU second."""
    counts, timings, cpu = result["counts"], result["timings"], result["cpu_s"]
    waiting = sum(t["waiting_s"] for t in timings)
    waiting_cpu = sum(t["waiting_cpu_s"] for t in timings)
    wall = sum(t["wall_s"] for t in timings)
    claims = counts["train_claims"] + counts["eval_claims"]
    results = counts["train_results"] + counts["eval_results"]
    empty = counts["train_empty"] + counts["eval_empty"]
    rates = {
        "claims_per_s": claims / waiting,
        "results_per_s": results / waiting,
        "ops_per_waiting_cpu_s": (claims + results) / waiting_cpu if waiting_cpu else math.nan,
        "episodes_per_waiting_cpu_s": results / waiting_cpu if waiting_cpu else math.nan,
        "ops_per_episode": (claims + empty + results) / results if results else math.nan,
        "idle_fraction": 1.0 - sum(t["train_pending_s"] for t in timings) / wall,
        "generation_s": wall / len(timings),
        "waiting_s": waiting / len(timings),
        "waiting_cpu_s": waiting_cpu / len(timings),
        "update_s": sum(t["update_s"] for t in timings) / len(timings),
        "checkpoint_s": sum(t["checkpoint_s"] for t in timings) / len(timings),
        "archive_s": sum(t["archive_s"] for t in timings) / len(timings),
        "batch": float(result["batch"]),
        "queries": counts["queries"],
        "query_failures": counts["query_failures"],
        "empty_claims": empty,
        "empty_claims_eval": counts["eval_empty"],
        "population": result["population"],
        "master_run_cpu_s": cpu[-1] if cpu else 0.0,
    } | result["cpu"]
    if len(cpu) >= 2:  # the first generation's CPU would include the master's start-up
        per_generation = (cpu[-1] - cpu[0]) / (len(cpu) - 1)
        rates["master_cpu_s"] = per_generation
        rates["ops_per_master_cpu_s"] = (claims + results) / len(timings) / per_generation
    return rates


def _master_figures(rates: dict[int, dict[str, float]]) -> list[Figure]:
    """Ops/s (and its parts) at the most workers; generation time at the most over the least."""
    most, least = max(rates), min(rates)
    top, bottom = rates[most], rates[least]
    ops = top["claims_per_s"] + top["results_per_s"]
    what = f"{most} simulated workers, population {top['population']:,}; per second of waiting"
    ops_goal = at_least(ops / 2000.0, 1.0)
    claims_goal = at_least(top["claims_per_s"] / 1000.0, 1.0)
    results_goal = at_least(top["results_per_s"] / 1000.0, 1.0)
    cpu_goal = at_least(top["ops_per_waiting_cpu_s"] / 2000.0, 1.0)
    generation_goal = at_most(top["generation_s"] / bottom["generation_s"], 2.0)
    idle = {key: top[key] for key in ("generation_s", "update_s", "checkpoint_s", "archive_s")}
    per_episode = f"claims (granted or empty) + results an episode, up to {top['batch']:g} a claim"
    times = {f"generation_s_{n}": rates[n]["generation_s"] for n in sorted(rates)}
    return [
        Figure("master_ops_per_s_256", ops, 2000.0, "ops/s",
               f"goal: 2,000/s ({what})", *ops_goal, details=top),
        Figure("master_claims_per_s_256", top["claims_per_s"], 1000.0, "claims/s",
               f"half the ops goal (granted claims; {what})", *claims_goal),
        Figure("master_results_per_s_256", top["results_per_s"], 1000.0, "results/s",
               f"half the ops goal (accepted results; {what})", *results_goal),
        Figure("master_ops_per_cpu_s_256", top["ops_per_waiting_cpu_s"], 2000.0, "ops/CPU-s",
               f"goal: 2,000 per CPU-second of the master while it waits ({most} workers)",
               *cpu_goal),
        Figure("master_ops_per_episode_256", top["ops_per_episode"], 2.0, "ops/episode",
               f"1 claim + 1 result ({per_episode})", "–", None),
        Figure("master_idle_fraction_256", top["idle_fraction"], 1.0, "fraction",
               f"a generation with no task for a worker that asks ({most} workers)", "–", None,
               details=idle),
        Figure("master_generation_256_vs_16", top["generation_s"], bottom["generation_s"], "s",
               f"the same master's time per generation with {least} simulated workers",
               *generation_goal, details=times),
    ]  # fmt: skip


def measure_master_load(settings: BenchSettings) -> list[Figure]:
    """One master run per simulated worker count; the master's figures of the load rig."""
    rates = {}
    for workers in settings.scale_workers:
        rates[workers] = _rates(_master_run(settings, workers))
        log.info("scale: %d simulated workers: %s", workers, rates[workers])
    return _master_figures(rates)


# --- archive replicas -----------------------------------------------------------------------


def replicas_available() -> bool:
    """Whether ``nsres archive`` takes ``--replica NAME`` (its parser, as ``--help`` shows)."""
    from services.cli import build_parser

    _, unknown = build_parser("archive").parse_known_args(["archive", "--replica", "a"])
    return not unknown


def _archive_folders(
    settings: BenchSettings, runs: dict[int, str], replicas: bool
) -> tuple[list[np.ndarray], Callable[[], np.ndarray]]:
    """One archive of lineage BCs on disk, copied to each replica's folder: its BCs, and
    the maker of more BCs like them (for queries)."""
    data = settings.root / "runs"
    archive, make = build_archive(
        settings.replica_entries, settings.replica_steps, data / runs[1] / "archive"
    )
    source, bcs = archive.path, list(archive.bcs)
    archive.close()
    assert source is not None
    for name in REPLICAS if replicas else ():
        folder = data / runs[2] / f"archive-{name}"
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, folder / source.name)
    return bcs, make


def pin(pid: int, core: int) -> bool:
    """Keep every thread of process pid (and those it starts later) on one core; False if
    this machine cannot (one core, or no affinity calls)."""
    cores = os.cpu_count() or 1
    if cores < 2 or not hasattr(os, "sched_setaffinity"):
        return False
    tasks = (
        [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        if os.path.isdir(f"/proc/{pid}/task")
        else [pid]
    )
    for task in tasks:
        with contextlib.suppress(OSError):  # a thread that has just ended
            os.sched_setaffinity(task, {core % cores})
    return True


def _start_archives(
    settings: BenchSettings, endpoint: str, runs: dict[int, str]
) -> dict[str, subprocess.Popen]:
    """The single archive of runs[1] and, when there is runs[2], its two replicas, by name
    ("single", "a", "b"), each pinned to its core."""
    data, logs = str(settings.root / "runs"), settings.root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    single = ["--run", runs[1], "--data-dir", data]
    procs = {"single": service("archive", endpoint, single, logs / f"{runs[1]}.log")}
    for name in REPLICAS if 2 in runs else ():
        extra = ["--run", runs[2], "--data-dir", data, "--replica", name]
        procs[name] = service("archive", endpoint, extra, logs / f"{runs[2]}-{name}.log")
    for name, proc in procs.items():
        pin(proc.pid, CORES[name])
    return procs


CORES = {"single": 0, "a": 0, "b": 1}
"""The core each archive process is pinned to: each replica of the pair has its own, and the
single archive one core, as the first replica."""


class StandIn:
    """The master of a bench run of archives, as far as they need one: it serves the spec
    (the run's BC form) and states the head of the archive chain over ``bcs``."""

    def __init__(self, session: Any, run: str, bcs: list[np.ndarray], steps: int) -> None:
        from common import wire
        from common.bus import MasterBus
        from common.protocols.chain import Chain

        head = Chain(run, bcs).head
        spec = wire.Spec(run=run, config={}, num_params=1, ref_batch=None, created=time.time(),
                         bc_form=wire.BcForm("uint8", 128, steps).describe())  # fmt: skip
        stated = wire.ArchiveHead(run=run, size=head.size, chain=head.value)
        self.bus = MasterBus(session, run)
        self.bus.serve_spec(lambda: spec)
        self.bus.serve_archive_head(lambda: stated)

    def close(self) -> None:
        """Stop serving."""
        self.bus.close()


def _wait_archives(bench: Any, runs: dict[int, str], timeout: float) -> None:
    """Wait until every archive process has loaded its BCs and serves (its token is up)."""
    from common.bus import ObserverBus

    observer, deadline = ObserverBus(bench), time.monotonic() + timeout
    for count, run in runs.items():
        while len([a for a in observer.alive(run, 1.0) if a.role == "archive"]) < count:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{count} archive(s) of {run} not up in {timeout:.0f} s")
            time.sleep(0.2)


class Encoded:
    """A NoveltyQuery encoded once: the bus sends the same bytes every time it is asked, so
    that the client threads cost the bench's cores little (they stand in for many workers)."""

    def __init__(self, query: Any) -> None:
        self.run, self.bcs, self.TYPE = query.run, query.bcs, query.TYPE
        self._bytes = query.to_bytes()

    def to_bytes(self) -> bytes:
        """The query's bytes, as encoded at first."""
        return self._bytes


def _client(bus: Any, queries: list[Encoded], stop: threading.Event, answered: list[int]) -> None:
    """Ask the novelty of one query after another until stopped; count the answers."""
    from common import wire

    n = 0
    while not stop.is_set():
        if isinstance(bus.query_novelty(queries[n % len(queries)]), wire.NoveltyReply):
            answered[0] += 1
        n += 1


def _encoded(run: str, version: int, queries: list[dict]) -> list[Encoded]:
    """Each packed BC as a NoveltyQuery of run against snapshot version, encoded once."""
    from common import wire

    return [
        Encoded(wire.NoveltyQuery(run=run, version=version, k=10, bcs=(bc,), exclude=None,
                                  lid_clip=True))
        for bc in queries
    ]  # fmt: skip


def _query_round(
    sessions: list[Any], target: tuple[str, int], queries: list[dict], clients: int, seconds: float
) -> tuple[int, float]:
    """``clients`` threads querying snapshot ``target`` (run, version) for ``seconds``, each
    starting at its own query: answered queries and elapsed time."""
    from common.bus import WorkerBus

    run, version = target
    stop, encoded = threading.Event(), _encoded(run, version, queries)
    buses = [WorkerBus(sessions[i % len(sessions)], run, f"query-{i}") for i in range(clients)]
    answered = [[0] for _ in buses]
    threads = [
        threading.Thread(
            target=_client, args=(bus, encoded[i:] + encoded[:i], stop, answered[i]), daemon=True
        )
        for i, bus in enumerate(buses)
    ]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    time.sleep(seconds)
    stop.set()
    for thread in threads:
        thread.join(timeout=60.0)
    elapsed = time.perf_counter() - start
    for bus in buses:
        bus.close()
    return sum(a[0] for a in answered), elapsed


class Tally:
    """Each archive process's CPU seconds and answered queries, between two readings."""

    def __init__(
        self, observer: Any, procs: dict[str, subprocess.Popen], runs: dict[int, str]
    ) -> None:
        self.observer, self.procs, self.runs = observer, procs, runs
        self.cpu: dict[str, float] = collections.defaultdict(float)
        self.answered: dict[str, float] = collections.defaultdict(float)
        self._last = self._reading()

    def _reading(self) -> dict[str, tuple[float, int]]:
        """(CPU seconds, queries answered) of every archive process now."""
        answered = {}
        for run in self.runs.values():
            for info in self.observer.archive_replica_infos(run, 5.0).values():
                folder = Path(info.path).parent.name  # archive/, archive-a/, archive-b/
                name = "single" if info.run == self.runs[1] else folder.removeprefix("archive-")
                answered[name] = info.answered
        return {n: (cpu_seconds(p.pid), answered.get(n, 0)) for n, p in self.procs.items()}

    def add(self) -> None:
        """Count what each process did since the last reading."""
        now = self._reading()
        for name, (cpu, answered) in now.items():
            self.cpu[name] += cpu - self._last[name][0]
            self.answered[name] += answered - self._last[name][1]
        self._last = now

    def skip(self) -> None:
        """Leave out what each process did since the last reading."""
        self._last = self._reading()

    def details(self) -> dict[str, float]:
        """CPU seconds per query of each archive process, and each replica's share."""
        out = {f"cpu_s_per_query_{n}": self.cpu[n] / max(self.answered[n], 1.0)
               for n in self.procs}  # fmt: skip
        pair = sum(self.answered[n] for n in REPLICAS)
        for name in REPLICAS if pair else ():
            out[f"share_{name}"] = self.answered[name] / pair
        return out


def _query_rates(
    settings: BenchSettings, sessions: list[Any], runs: dict[int, str], queries: list[dict],
    tally: Tally,
) -> dict[str, float]:  # fmt: skip
    """Queries/s per replica count, rounds in ``replica_order`` after one warm-up round each
    (each query thread of an archive builds its own index first), and one query at a time."""
    clients, seconds = settings.replica_clients, settings.replica_round_s
    targets = {count: (run, settings.replica_entries) for count, run in runs.items()}
    for target in targets.values():
        _query_round(sessions, target, queries, clients, seconds)
    tally.skip()
    answered: dict[int, int] = collections.defaultdict(int)
    elapsed: dict[int, float] = collections.defaultdict(float)
    for count in settings.replica_order:
        if count in targets:
            done, spent = _query_round(sessions, targets[count], queries, clients, seconds)
            answered[count] += done
            elapsed[count] += spent
            tally.add()
            log.info("scale: %d archive(s): %.1f queries/s", count, done / spent)
    done, spent = _query_round(sessions, targets[1], queries, 1, seconds)
    rates = {f"queries_per_s_{count}": answered[count] / elapsed[count] for count in targets}
    return rates | {"serial_per_s": done / spent} | tally.details()


def _replica_figures(rates: dict[str, float], available: bool, pinned: bool) -> list[Figure]:
    """Queries/s with one archive and two replicas, the speedup and the smaller replica's
    share of the queries (or why they are missing)."""
    from services.archive.service import NOVELTY_THREADS

    one, serial = rates["queries_per_s_1"], rates["serial_per_s"]
    two = rates.get("queries_per_s_2", math.nan)
    share = min((rates[f"share_{n}"] for n in REPLICAS if f"share_{n}" in rates), default=0.0)
    cores = {"cores": float(os.cpu_count() or 1), "archive_threads": float(NOVELTY_THREADS),
             "pinned": float(pinned)}  # fmt: skip
    cores |= {k: v for k, v in rates.items() if k.startswith(("cpu_s_per_query", "share_"))}
    missing = "" if available else UNAVAILABLE
    goal, met = at_least(two / one, 1.8) if available else ("≥ 1.8", None)
    share_goal, share_met = at_least(share, 0.4) if available else ("≥ 0.4", None)
    serial_is = "one query at a time to the single archive"
    return [
        Figure("archive_queries_per_s_1", one, serial, "queries/s",
               f"{serial_is} (this: many in flight)", "–", None, details=rates),
        Figure("archive_queries_per_s_2", two, serial, "queries/s",
               f"{serial_is} (this: many in flight, 2 replicas)", "–", None,
               unavailable=missing),
        Figure("archive_replicas_speedup", two, one, "queries/s",
               "the same queries to one archive, in the same rounds", goal, met,
               details=cores, unavailable=missing, published=tuple(sorted(cores))),
        Figure("archive_replica_share_min", share if available else math.nan, 1.0, "share",
               "every query of the two-replica rounds (an even split is 0.5)",
               share_goal, share_met, unavailable=missing),
    ]  # fmt: skip


def measure_replicas(settings: BenchSettings) -> list[Figure]:
    """Novelty queries/s of one archive against two replicas of it, side by side."""
    from common import wire
    from common.bus import ObserverBus

    available = replicas_available()
    pid = os.getpid()
    runs = {1: f"bench-replicas-1-{pid}"} | ({2: f"bench-replicas-2-{pid}"} if available else {})
    bcs, make = _archive_folders(settings, runs, available)
    queries = [wire.pack_bc(make()) for _ in range(32)]
    with router() as endpoint, contextlib.ExitStack() as stack:
        sessions = _sessions(stack, endpoint, settings.replica_clients)
        for run in runs.values():
            stack.callback(StandIn(sessions[0], run, bcs, settings.replica_steps).close)
        procs = _start_archives(settings, endpoint, runs)
        stack.callback(stop_all, list(procs.values()))
        _wait_archives(sessions[0], runs, 600.0)
        pinned = all(pin(proc.pid, CORES[name]) for name, proc in procs.items())
        tally = Tally(ObserverBus(sessions[0]), procs, runs)
        rates = _query_rates(settings, sessions, runs, queries, tally)
    log.info("scale: archive queries/s %s (replicas %s)", rates, available or UNAVAILABLE)
    return _replica_figures(rates, available, pinned)


def measure_scale(settings: BenchSettings) -> list[Figure]:
    """The load rig: the master under many simulated workers, the archive replicas, then
    two runs on one pool (``services.bench.pool``)."""
    from services.bench.pool import measure_pool

    return measure_master_load(settings) + measure_replicas(settings) + measure_pool(settings)
