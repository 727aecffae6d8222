"""The pool figure of the load rig (``nsres bench --only scale``): two runs on one pool.

``pool_workers`` simulated following workers (threads of this process, a few zenoh
sessions) serve every run on the bus as ``nsres worker --follow`` does: each has a
:class:`~common.protocols.sharing.FairShare` of its runs that names the run of its next
claim; a claim that brings nothing makes that run wait, paced as a real worker's
(``common.protocols.pacing.idle_wait``), until its next job comes. An episode is a sleep
of about ``fake_episode_s`` (0.5–1.5 ×, fixed by the task), and a train task asks its
run's archive for the novelty of a real RAM BC (:class:`~services.bench.harness.
FakeWorker`). Each run is a real master process at the load rig's settings
(``BenchSettings.scale_master``) with a real archive process, all on one router, which runs
as its own process (``harness.router_process``).

- ``pool_two_runs_vs_one``: episodes per second, from the first result to the last, of two
  runs started together on the pool, against one run alone on the same pool (goal ≥ 1.5).
  While one run is in its serial part (the ES update, checkpoints, the evaluation episodes,
  a job's last tasks) most of the pool has nothing of it to play; a second run fills that.

Both runs and the run alone are the same config under other run ids. Everything shares
this machine's cores: on two cores the masters, archives and the simulated pool contend,
so the figure is only meaningful on a machine with cores to spare for them. The details
say how busy the machine's cores were from the first result to the last (``cpu_busy_1``,
``cpu_busy_2``, from ``/proc/stat``): a run alone that keeps them near 100 % busy leaves a
second run no time to fill, and the figure then measures the machine, not the pool.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.bench.harness import (
    FakeWorker,
    JobFeed,
    real_bc,
    router_process,
    service,
    session,
    stop_all,
    wait_exit,
)
from services.bench.master import bench_config, write_preset
from services.bench.report import BenchSettings, Figure, at_least
from services.bench.scale import WORKERS_PER_SESSION

if TYPE_CHECKING:
    from common.config import Config

log = logging.getLogger("nsres.bench")


POLL_S = 0.5
"""A simulated worker's idle poll, a real worker's ``WorkerSettings.idle_poll_s``."""


class PoolWorker:
    """One simulated following worker: a FakeWorker per run, served in turn by FairShare."""

    def __init__(self, fakes: dict[str, FakeWorker]) -> None:
        from common.protocols.sharing import FairShare

        self.fakes, self.share, self.wake = fakes, FairShare(), threading.Event()
        self.empty: collections.Counter[str] = collections.Counter()
        for run, fake in fakes.items():
            self.share.add(run, time.monotonic())
            fake.feed.listen(functools.partial(self._poke, run))
        self.thread = threading.Thread(target=self._serve, name="pool-worker", daemon=True)

    def close(self) -> None:
        """Stop serving (every run's feed ends) and undeclare."""
        for fake in self.fakes.values():
            fake.close()
        self.thread.join(timeout=5.0)

    def _poke(self, run: str) -> None:
        """A new job of run, or its end: its turn is due."""
        self.share.poke(run, time.monotonic())
        self.wake.set()

    def _serve(self) -> None:
        """Turns until every run is over."""
        while self.share.runs():
            now = time.monotonic()
            run = self.share.next(now)
            if run is None:
                self.wake.wait(min(self.share.wait_s(now) or POLL_S, POLL_S))
                self.wake.clear()
            elif self.fakes[run].feed.done.is_set():
                self.share.remove(run)
            else:
                self._turn(run)

    def _turn(self, run: str) -> None:
        """One claim of run and its task, played, accounted as a real worker's turn."""
        from common.protocols.pacing import idle_wait

        start = time.monotonic()
        played = self.fakes[run].turn()
        wait = 0.0 if played else idle_wait(self.empty[run], POLL_S)
        self.empty[run] = 0 if played else self.empty[run] + 1
        end = time.monotonic()
        self.share.turn(run, end - start, wait, end)


class CpuBusy:
    """The fraction of the machine's CPU time that was busy, sampled from ``/proc/stat``
    every ``every_s`` in a thread (NaN where there is no ``/proc/stat``)."""

    def __init__(self, every_s: float = 0.1) -> None:
        self.samples: list[tuple[float, int, int]] = []
        """(time.monotonic(), busy jiffies, all jiffies) of every sample."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, args=(every_s,), daemon=True)

    def __enter__(self) -> CpuBusy:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _sample(self, every_s: float) -> None:
        """Sample until stopped, and once more as it stops (so a span that ends just before
        has a sample after it)."""
        while True:
            self._take()
            if self._stop.wait(every_s):
                self._take()
                return

    def _take(self) -> None:
        """One sample of the machine's busy and total jiffies (none without /proc/stat)."""
        with contextlib.suppress(OSError, ValueError, IndexError):
            line = Path("/proc/stat").read_text().split("\n", 1)[0]
            times = [int(v) for v in line.split()[1:9]]  # up to steal: guest is in user
            idle = times[3] + times[4]  # idle + iowait
            self.samples.append((time.monotonic(), sum(times) - idle, sum(times)))

    def between(self, first: float, last: float) -> float:
        """Busy fraction from the last sample at or before first to the first at or after
        last (NaN with fewer than two samples there)."""
        before = [s for s in self.samples if s[0] <= first] or self.samples[:1]
        after = [s for s in self.samples if s[0] >= last] or self.samples[-1:]
        if not before or not after or after[0][2] <= before[-1][2]:
            return math.nan
        (_, busy0, all0), (_, busy1, all1) = before[-1], after[0]
        return (busy1 - busy0) / (all1 - all0)


def _pool(
    stack: contextlib.ExitStack, endpoint: str, configs: list[Config], settings: BenchSettings
) -> list[PoolWorker]:
    """The simulated pool serving every run of configs, started; closed with the stack."""
    count = settings.pool_workers
    sessions = [stack.enter_context(session(endpoint))
                for _ in range(max(1, math.ceil(count / WORKERS_PER_SESSION)))]  # fmt: skip
    bc = real_bc(configs[0].env.timestep_limit)
    feeds = {(i, c.run.run_id): JobFeed(own, c.run.run_id, f"pool-feed-{i}")
             for i, own in enumerate(sessions) for c in configs}  # fmt: skip
    for feed in feeds.values():
        stack.callback(feed.close)
    workers = []
    for n in range(count):
        at = n % len(sessions)
        fakes = {c.run.run_id: FakeWorker(sessions[at], c.run.run_id, f"pool-{n}", bc,
                                          settings.fake_episode_s, query_novelty=True,
                                          k=c.novelty.k, feed=feeds[at, c.run.run_id])
                 for c in configs}  # fmt: skip
        workers.append(PoolWorker(fakes))
    for worker in workers:
        stack.callback(worker.close)
        worker.thread.start()
    return workers


def _pool_run(settings: BenchSettings, runs: int) -> dict[str, float]:
    """``runs`` master runs started together on one simulated pool: the episodes played,
    from the first result to the last, and their rate."""
    pid, data = os.getpid(), str(settings.root / "runs")
    configs = [
        bench_config(settings, f"bench-pool-{runs}-{i}-{pid}", settings.scale_master,
                     settings.pool_generations)
        for i in range(runs)
    ]  # fmt: skip
    log_dir = settings.root / "logs"  # beside every other log of the bench
    log_dir.mkdir(parents=True, exist_ok=True)
    router_log = log_dir / f"pool-router-{runs}-{pid}.log"
    with router_process(router_log) as endpoint, contextlib.ExitStack() as stack, CpuBusy() as cpu:
        masters, procs = [], []
        for config in configs:
            preset, _ = write_preset(settings, config)
            run, logs = config.run.run_id, preset.parent
            procs.append(service("archive", endpoint, ["--run", run, "--data-dir", data],
                                 logs / "archive.log"))  # fmt: skip
            masters.append((service("master", endpoint, ["--config", str(preset), "--no-progress"],
                                    logs / "master.log"), logs / "master.log"))  # fmt: skip
        stack.callback(stop_all, [*procs, *(m for m, _ in masters)])
        workers = _pool(stack, endpoint, configs, settings)
        for master, log_file in masters:
            wait_exit(master, 900, f"the pool rig's master ({runs} run(s))", log_file)
    return _span([f for w in workers for f in w.fakes.values()], cpu)


def _span(fakes: list[FakeWorker], cpu: CpuBusy) -> dict[str, float]:
    """Episodes, the seconds from the first result to the last, episodes/s, and the busy
    fraction of the machine's cores over those seconds."""
    episodes = sum(f.counts["train_results"] + f.counts["eval_results"] for f in fakes)
    first, last = min(f.first for f in fakes), max(f.last for f in fakes)
    span = last - first if last > first else math.nan
    return {"episodes": float(episodes), "span_s": span, "episodes_per_s": episodes / span,
            "cpu_busy": cpu.between(first, last)}  # fmt: skip


def measure_pool(settings: BenchSettings) -> list[Figure]:
    """One run alone on the simulated pool, then two runs together on it."""
    rates = {runs: _pool_run(settings, runs) for runs in (1, 2)}
    log.info("scale: pool of %d simulated workers: %s", settings.pool_workers, rates)
    one, two = rates[1]["episodes_per_s"], rates[2]["episodes_per_s"]
    details: dict[str, Any] = {f"{key}_{runs}": value for runs, rate in rates.items()
                               for key, value in rate.items()}  # fmt: skip
    details |= {"workers": float(settings.pool_workers), "cores": float(os.cpu_count() or 1)}
    return [
        Figure("pool_two_runs_vs_one", two, one, "episodes/s",
               f"one run alone on the same {settings.pool_workers} simulated following workers",
               *at_least(two / one, 1.5), details=details,
               published=("cpu_busy_1", "cpu_busy_2", "cores")),
    ]  # fmt: skip
