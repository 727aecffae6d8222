"""What the master tells the people watching it: a job's progress bar, where each
generation's time went, the counters of each metrics row, and a one-line summary.

Nothing here touches the bus: the master publishes its Status itself, from these numbers.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.algorithm.tasks import Phase

__all__ = [
    "LOGGED_DROPS",
    "Drops",
    "GenerationTimings",
    "Increments",
    "Progress",
    "Stopwatch",
    "best_so_far",
    "summary",
]

log = logging.getLogger("nsres.master")

REFRESH_S = 0.5
"""Seconds between two refreshes of the progress bar and the Status, at least."""

LOGGED_DROPS = 5
"""Dropped results logged per reason and job; the rest are only counted."""


@dataclass(frozen=True)
class GenerationTimings:
    """Where one generation's wall time went, in seconds (see ``MasterSettings.on_generation``)."""

    generation: int
    wall_s: float
    """From the start of the generation until its metrics and checkpoints are written."""
    waiting_s: float
    """Waiting for the workers' results (the master's replays of checked tasks included)."""
    archive_s: float
    """Novelty queries and archive adds, retries included."""
    update_s: float
    """From the end of the train job to the start of the eval job: the ES update (eq. 3)."""
    checkpoint_s: float
    """Writing the latest (and best) checkpoint."""
    waiting_cpu_s: float = 0.0
    """CPU seconds of the master process (every thread, zenoh's included) while it waited:
    what serving the workers' claims and results cost it."""
    train_pending_s: float = 0.0
    """From the train job's publication until its last untouched task was granted: the time
    during which a worker that asks gets work (after it, the workers that finish idle until
    the next generation's train job, but for the evaluation episodes and any reassigned task)."""


@dataclass(frozen=True)
class Mark:
    """The stopwatch at the start of a generation."""

    start: float
    seconds: dict[str, float]
    cpu: dict[str, float]


class Stopwatch:
    """Seconds spent so far waiting for workers ("waiting"), on the archive ("archive"),
    between a train job and the next eval job ("update"), and with the train job's tasks
    pending ("train_pending"); and the process's CPU seconds in each timed block."""

    def __init__(
        self,
        clock: Callable[[], float] = time.perf_counter,
        cpu_clock: Callable[[], float] = time.process_time,
    ) -> None:
        self.clock, self.cpu_clock = clock, cpu_clock
        self.seconds: collections.defaultdict[str, float] = collections.defaultdict(float)
        self.cpu: collections.defaultdict[str, float] = collections.defaultdict(float)
        self._train_end: float | None = None

    @contextmanager
    def timing(self, what: str) -> Iterator[None]:
        """Add the seconds (and the process's CPU seconds) spent in the block to ``what``."""
        start, cpu = self.clock(), self.cpu_clock()
        try:
            yield
        finally:
            self.seconds[what] += self.clock() - start
            self.cpu[what] += self.cpu_clock() - cpu

    def add(self, what: str, seconds: float) -> None:
        """Add seconds measured elsewhere to ``what`` (a train job's pending time)."""
        self.seconds[what] += seconds

    def job_starts(self, phase: Phase) -> None:
        """A job is published: an eval job after a train job ends the ES update."""
        if phase == Phase.EVAL and self._train_end is not None:  # the ES update ran since
            self.seconds["update"] += self.clock() - self._train_end
            self._train_end = None

    def job_ends(self, phase: Phase) -> None:
        """A job has all its results: after a train job the ES update starts."""
        if phase == Phase.TRAIN:
            self._train_end = self.clock()

    def mark(self) -> Mark:
        """The stopwatch now, to measure a generation from."""
        return Mark(self.clock(), dict(self.seconds), dict(self.cpu))

    def timings(self, mark: Mark, generation: int, checkpoint_s: float) -> GenerationTimings:
        """Where the time since mark went."""
        return GenerationTimings(
            generation=generation,
            wall_s=self.clock() - mark.start,
            waiting_s=self._since(mark, "waiting"),
            archive_s=self._since(mark, "archive"),
            update_s=self._since(mark, "update"),
            checkpoint_s=checkpoint_s,
            waiting_cpu_s=self.cpu["waiting"] - mark.cpu.get("waiting", 0.0),
            train_pending_s=self._since(mark, "train_pending"),
        )

    def _since(self, mark: Mark, what: str) -> float:
        return self.seconds[what] - mark.seconds.get(what, 0.0)


class Progress:
    """A job's progress bar: episodes done, steps/s and live workers (when enabled)."""

    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        from tqdm import tqdm  # only the master needs it, when it runs

        self.total = total
        self.bar = tqdm(
            total=total,
            desc=desc,
            unit="ep",
            leave=False,
            dynamic_ncols=True,
            disable=None if enabled else True,
        )
        self._start = self._next = time.monotonic()

    def due(self) -> bool:
        """Whether REFRESH_S has passed since the last refresh (and so one starts now)."""
        if time.monotonic() < self._next:
            return False
        self._next = time.monotonic() + REFRESH_S
        return True

    def show(self, done: int, steps: int, workers: int) -> None:
        """Show done episodes, the job's steps per second and the live workers."""
        self.bar.update(done - self.bar.n)
        rate = steps / max(time.monotonic() - self._start, 1e-9)
        self.bar.set_postfix_str(f"{rate:,.0f} steps/s, {workers} workers", refresh=False)

    def close(self) -> None:
        """Fill the bar and take it off the terminal."""
        self.bar.update(self.total - self.bar.n)
        self.bar.close()


class Drops:
    """Dropped results: counted in all, and the first few of each reason per job logged."""

    def __init__(self) -> None:
        self.total = 0
        self._this_job: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def drop(self, job_id: int, task_id: int, worker: str, reason: str) -> None:
        """Count one dropped result; log it if it is among the first of its kind this job."""
        kind = reason.split(":")[0]
        with self._lock:
            self.total += 1
            self._this_job[kind] += 1
            seen = self._this_job[kind]
        if seen <= LOGGED_DROPS:
            more = " (more of these in this job are only counted)" if seen == LOGGED_DROPS else ""
            log.info(
                "dropped result job %d task %d from %s: %s%s",
                job_id, task_id, worker, reason, more,
            )  # fmt: skip

    def add(self, n: int) -> None:
        """Count n results dropped at once (a distrusted worker's; logged by the caller)."""
        with self._lock:
            self.total += n

    def new_job(self) -> None:
        """Start counting the next job's kinds afresh."""
        with self._lock:
            self._this_job.clear()


class Increments:
    """Each metrics row's share of the run's running counters."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}

    def since_last(self, totals: Mapping[str, int]) -> dict[str, int]:
        """Every counter's growth since the previous row (since the run started, at first)."""
        grown = {name: value - self._last.get(name, 0) for name, value in totals.items()}
        self._last = dict(totals)
        return grown


def best_so_far(best: float, returns: list[float]) -> float:
    """The best of best and returns; 0 before any finite one."""
    top = max([best, *returns])
    return float(top) if np.isfinite(top) else 0.0


def summary(metrics: dict[str, Any]) -> str:
    """One line per generation: best and mean return, eval return, KNN, LID, archive size."""
    steps_per_s = metrics["timesteps"] / max(metrics["wall_s"], 1e-9)
    return (
        "gen {generation:>3} parent {parent} | return max {return_max:.1f} mean {return_mean:.1f}"
        " | eval {eval_return:.1f} (best eval {best_eval_return:.1f}) | knn {knn_mean:.3g}"
        " lid {lid_mean:.3g} | archive {archive_size} | {episodes} ep {timesteps} steps"
        " {steps_per_s:,.0f} steps/s | {wall_s:.1f}s"
    ).format(**metrics, steps_per_s=steps_per_s)
