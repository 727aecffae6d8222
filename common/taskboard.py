"""Exactly-once bookkeeping for the tasks of one job, free of any transport.

The master hands tasks to workers that ask (pull, so a fast worker simply asks more often),
each under a lease. A task whose worker leaves (its liveliness token disappears) or whose
lease runs out goes back to the pending pool and is handed to someone else. The first valid
result of a task is kept; any later one (a duplicate, a straggler from a revoked lease, a
result for another job) is dropped and counted. Because a task's result depends only on the
task, it does not matter which worker's copy is kept.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

__all__ = ["TaskBoard"]

R = TypeVar("R")


@dataclass
class _Lease:
    worker: str
    deadline: float


@dataclass
class TaskBoard(Generic[R]):
    """Pending, leased and done task ids of the current job; thread-safe."""

    job_id: int
    num_tasks: int
    lease_s: float = 300.0
    clock: Callable[[], float] = time.monotonic
    pending: list[int] = field(init=False)
    leases: dict[int, _Lease] = field(default_factory=dict, init=False)
    results: dict[int, R] = field(default_factory=dict, init=False)
    dropped: Counter = field(default_factory=Counter, init=False)
    reassigned: int = field(default=0, init=False)
    _lock: threading.Condition = field(default_factory=threading.Condition, init=False)

    def __post_init__(self) -> None:
        self.pending = list(range(self.num_tasks))

    def claim(self, worker: str, job_id: int, max_tasks: int) -> list[int]:
        """Lease up to max_tasks pending tasks (lowest ids first) to worker."""
        with self._lock:
            self._expire()
            if job_id != self.job_id:
                return []
            granted, self.pending = self.pending[:max_tasks], self.pending[max_tasks:]
            deadline = self.clock() + self.lease_s
            for task in granted:
                self.leases[task] = _Lease(worker, deadline)
            return granted

    def submit(self, job_id: int, task_id: int, result: R) -> str:
        """Record a result; returns 'accepted' or the reason it was dropped (and counts it)."""
        with self._lock:
            if job_id != self.job_id:
                reason = "old-job" if job_id < self.job_id else "unknown-job"
            elif not 0 <= task_id < self.num_tasks:
                reason = "unknown-task"
            elif task_id in self.results:
                reason = "duplicate"
            else:
                self.results[task_id] = result
                self.leases.pop(task_id, None)
                if task_id in self.pending:
                    self.pending.remove(task_id)
                self._lock.notify_all()
                return "accepted"
            self.dropped[reason] += 1
            return reason

    def release_worker(self, worker: str) -> int:
        """Return every task leased to worker to the pending pool; how many there were."""
        with self._lock:
            tasks = [t for t, lease in self.leases.items() if lease.worker == worker]
            self._requeue(tasks)
            return len(tasks)

    def _expire(self) -> None:
        """Requeue the tasks whose lease has run out (caller holds the lock)."""
        now = self.clock()
        self._requeue([t for t, lease in self.leases.items() if lease.deadline <= now])

    def _requeue(self, tasks: list[int]) -> None:
        """Put leased tasks back in the pending pool, keeping it sorted."""
        for task in tasks:
            del self.leases[task]
        if tasks:
            self.reassigned += len(tasks)
            self.pending = sorted(self.pending + tasks)
            self._lock.notify_all()

    def done(self) -> bool:
        """Whether every task has a result."""
        with self._lock:
            return len(self.results) == self.num_tasks

    def wait(self, timeout: float) -> bool:
        """Block until all results are in or timeout passes; expire leases meanwhile."""
        with self._lock:
            self._expire()
            if len(self.results) < self.num_tasks:
                self._lock.wait(timeout)
            return len(self.results) == self.num_tasks

    def ordered_results(self) -> list[R]:
        """Results in task order (only once done)."""
        with self._lock:
            if len(self.results) != self.num_tasks:
                raise RuntimeError(f"job {self.job_id}: {len(self.results)}/{self.num_tasks} done")
            return [self.results[t] for t in range(self.num_tasks)]

    def progress(self) -> tuple[int, int, int]:
        """(done, leased, pending) counts."""
        with self._lock:
            return len(self.results), len(self.leases), len(self.pending)
