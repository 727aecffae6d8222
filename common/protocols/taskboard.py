"""Exactly-once bookkeeping for the tasks of one job, free of any transport.

The master hands tasks to workers that ask (pull, so a fast worker simply asks more often),
each under a lease, and believes a result only from a worker that holds the task's lease
when the result arrives. A worker holds at most as many unfinished tasks as its claim asks
for, and no more than its share of the job. A task whose worker leaves (its liveliness
token disappears) or whose lease runs out goes back to the pool and is handed to someone
else; a worker whose lease on a task ran out does not get that task again while another
can take it. Everything else (a duplicate, a straggler from a revoked lease, a result from
a worker that was not given the task, a result for another job) is dropped and counted.
Because a task's result depends only on the task, it does not matter which worker's copy
is kept.

Guided grants. A claim gets at most its part of the untouched tasks left, 1/GUIDED_PARTS
of an even split among the alive workers (at least one): big grants while much is left,
single tasks at the job's end, so a worker may claim many at once (few claims per episode)
without holding the tail of the job while others idle. Which worker plays a task never
changes its result.

Backups. Once nothing is left to hand out, a worker that asks may get a second copy of a
task someone has held for ``backup_after_s``: a holder that died unseen (its token kept
alive by someone else) or that never plays delays the job by that long, not by the lease.

Verification. Each task in ``verify`` needs results from two different workers, and the
two must ``agree``; when they do not, the task is a conflict that the caller settles
(:meth:`TaskBoard.settle`, :meth:`TaskBoard.discard_worker`). A check that no other live
worker can take is an orphan (:meth:`TaskBoard.orphans`) for the caller to play itself.
"""

from __future__ import annotations

import bisect
import heapq
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from typing import Generic, TypeVar

__all__ = ["ARBITER", "TaskBoard"]

R = TypeVar("R")

GUIDED_PARTS = 2
"""A grant is at most the untouched tasks left over GUIDED_PARTS × the alive workers
(guided self-scheduling with factoring: Polychronopoulos and Kuck 1987, Hummel et al. 1992)."""

ARBITER = "(master)"
"""Name under which :meth:`TaskBoard.settle` records the caller's own result of a task."""


@dataclass
class _Lease:
    granted: float
    deadline: float


@dataclass
class TaskBoard(Generic[R]):
    """Leased and finished task ids of the current job; thread-safe."""

    job_id: int
    num_tasks: int
    lease_s: float = 300.0
    clock: Callable[[], float] = time.monotonic
    verify: frozenset[int] = frozenset()
    """Tasks that need two agreeing results from two different workers."""
    trusted: frozenset[int] = frozenset()
    """Tasks the caller also plays itself (``settle``) once a worker's result is in: they
    are complete only then."""
    agree: Callable[[R, R], bool] = field(default=lambda a, b: a == b)
    """Whether two results of one task are the same (bit for bit)."""
    backup_after_s: float = math.inf
    """Seconds a task is held before an idle worker may get a second copy of it."""
    leases: dict[int, dict[str, _Lease]] = field(default_factory=dict, init=False)
    outcomes: dict[int, dict[str, R]] = field(default_factory=dict, init=False)
    """Accepted results by task and worker."""
    results: dict[int, R] = field(default_factory=dict, init=False)
    """The result kept for each task (its first accepted one still standing)."""
    durations: list[float] = field(default_factory=list, init=False)
    """Seconds from grant to accepted result, one entry per accepted result."""
    dropped: Counter = field(default_factory=Counter, init=False)
    reassigned: int = field(default=0, init=False)
    conflicts: set[int] = field(default_factory=set, init=False)
    _expired: dict[int, set[str]] = field(default_factory=dict, init=False)
    _first_at: dict[int, float] = field(default_factory=dict, init=False)  # first result's time
    _fresh: list[int] = field(default_factory=list, init=False)  # no holder, no result: sorted
    _done: set[int] = field(default_factory=set, init=False)  # complete tasks
    _held: Counter = field(default_factory=Counter, init=False)  # leases held, by worker
    _deadlines: list[tuple[float, int, str]] = field(default_factory=list, init=False)  # heap
    _created: float = field(default=0.0, init=False)
    _drained_at: float | None = field(default=None, init=False)  # when _fresh last emptied
    _lock: threading.Condition = field(default_factory=threading.Condition, init=False)

    def __post_init__(self) -> None:
        self.verify = frozenset(t for t in self.verify if 0 <= t < self.num_tasks)
        self.trusted = frozenset(t for t in self.trusted if 0 <= t < self.num_tasks)
        for task in range(self.num_tasks):
            self.leases[task], self.outcomes[task] = {}, {}
        self._fresh = list(range(self.num_tasks))
        self._created = self.clock()
        self._drained_at = None if self._fresh else self._created

    # -- granting

    def claim(
        self, worker: str, job_id: int, max_tasks: int, alive: Collection[str] | None = None
    ) -> list[int]:
        """Lease tasks to worker: it then holds at most max_tasks (and its share) unfinished.

        ``alive`` are the workers that may take tasks now (None: do not limit shares).
        """
        with self._lock:
            self._expire()
            if job_id != self.job_id:
                return []
            held = self._held[worker]
            room = min(min(max_tasks, self._share(alive)) - held, self._guided(alive))
            granted: list[int] = []
            for task in self._grantable(worker, alive):
                if len(granted) >= room:
                    break
                self._lease(task, worker)
                granted.append(task)
            return granted

    def _lease(self, task: int, worker: str) -> None:
        now = self.clock()
        lease = _Lease(now, now + self.lease_s)
        if self.leases[task].get(worker) is None:
            self._held[worker] += 1
        self.leases[task][worker] = lease
        heapq.heappush(self._deadlines, (lease.deadline, task, worker))
        index = bisect.bisect_left(self._fresh, task)
        if index < len(self._fresh) and self._fresh[index] == task:
            del self._fresh[index]
            if not self._fresh:
                self._drained_at = now

    def _unlease(self, task: int, worker: str) -> _Lease | None:
        """Drop worker's lease on task, if it has one; the lease dropped."""
        lease = self.leases[task].pop(worker, None)
        if lease is not None:
            self._held[worker] -= 1
        return lease

    def _unlease_all(self, task: int) -> None:
        """Drop every lease on task (it needs no more copies)."""
        for worker in list(self.leases[task]):
            self._unlease(task, worker)

    def _refresh(self, task: int) -> None:
        """Put task back among the fresh ones if nobody holds it and it has no result."""
        if not self.leases[task] and not self.outcomes[task]:
            index = bisect.bisect_left(self._fresh, task)
            if index == len(self._fresh) or self._fresh[index] != task:
                self._fresh.insert(index, task)
                self._drained_at = None

    def _share(self, alive: Collection[str] | None) -> int | float:
        """The most unfinished tasks one worker may hold when alive workers share the job."""
        if alive is None:
            return math.inf
        copies = self.num_tasks + len(self.verify)
        return max(1, math.ceil(copies / max(1, len(alive))))

    def _guided(self, alive: Collection[str] | None) -> int | float:
        """The most tasks one grant may hold: its part of the untouched tasks left (see
        GUIDED_PARTS; None alive: no limit)."""
        if alive is None:
            return math.inf
        return max(1, math.ceil(len(self._fresh) / (GUIDED_PARTS * max(1, len(alive)))))

    def _grantable(self, worker: str, alive: Collection[str] | None) -> Iterator[int]:
        """Tasks worker may take, first untouched ones, then second copies, then backups."""
        found = False
        for task in list(self._fresh):  # a copy: granting edits the list
            if not self._timed_out(task, worker, alive):
                found = True
                yield task
        for task in sorted(self.verify - self._done):
            if self._wants(task, worker, alive, spare=0):
                found = True
                yield task
        now = self.clock()
        if found or now - self._oldest_grant(now) < self.backup_after_s:
            return  # no lease is old enough for a backup: no need to look at each one
        for task, holders in list(self.leases.items()):
            held = [lease.granted for lease in holders.values()]
            late = bool(held) and now - min(held) >= self.backup_after_s
            if late and self._wants(task, worker, alive, spare=1):
                yield task

    def _oldest_grant(self, now: float) -> float:
        """When the oldest lease held now was granted (``now`` if none is held).

        Every lease lasts lease_s, so the earliest deadline is the oldest grant; entries of
        the heap whose lease was dropped or renewed since are dropped from its top here.
        """
        while self._deadlines:
            deadline, task, worker = self._deadlines[0]
            lease = self.leases[task].get(worker)
            if lease is not None and lease.deadline == deadline:
                return lease.granted
            heapq.heappop(self._deadlines)
        return now

    def _wants(self, task: int, worker: str, alive: Collection[str] | None, spare: int) -> bool:
        """Whether task needs another holder (``spare`` more than it needs) and worker may be it."""
        outcomes, holders = self.outcomes[task], self.leases[task]
        if self._complete(task) or worker in outcomes or worker in holders:
            return False
        if len(outcomes) + len(holders) >= self._needs(task) + spare:
            return False
        return not self._timed_out(task, worker, alive)

    def _timed_out(self, task: int, worker: str, alive: Collection[str] | None) -> bool:
        """Whether worker let a lease on task run out while someone else could take it."""
        expired = self._expired.get(task, set())
        if worker not in expired:
            return False
        others = set(alive or ()) - expired - set(self.outcomes[task]) - {worker}
        return alive is None or bool(others)

    def _needs(self, task: int) -> int:
        return 2 if task in self.verify else 1

    def _complete(self, task: int) -> bool:
        return task in self._done

    def _update(self, task: int) -> None:
        """Recompute whether task is complete (after its results changed)."""
        outcomes = self.outcomes[task]
        enough = task not in self.trusted and len(outcomes) >= self._needs(task)
        if ARBITER in outcomes or enough:
            self._done.add(task)
        else:
            self._done.discard(task)

    # -- results

    def submit(self, job_id: int, task_id: int, worker: str, result: R) -> str:
        """Record a result; returns 'accepted' or the reason it was dropped (and counts it)."""
        with self._lock:
            reason = self._refusal(job_id, task_id, worker)
            if reason is not None:
                self.dropped[reason] += 1
                return reason
            lease = self._unlease(task_id, worker)
            if lease is not None:  # _refusal checked that worker holds it
                self.durations.append(self.clock() - lease.granted)
            self.outcomes[task_id][worker] = result
            self.results.setdefault(task_id, result)
            self._first_at.setdefault(task_id, self.clock())
            self._update(task_id)
            if self._complete(task_id):
                self._unlease_all(task_id)  # other copies are no longer needed
                if not self._agreeing(task_id):
                    self.conflicts.add(task_id)
            if self._all_done() or task_id in self.conflicts or task_id in self.trusted:
                self._lock.notify_all()  # else a waiter has nothing new to do: it times out
            return "accepted"

    def _refusal(self, job_id: int, task_id: int, worker: str) -> str | None:
        """Why a result cannot count, or None."""
        if job_id != self.job_id:
            return "old-job" if job_id < self.job_id else "unknown-job"
        if not 0 <= task_id < self.num_tasks:
            return "unknown-task"
        if self._complete(task_id):
            return "duplicate"
        if worker not in self.leases[task_id]:
            return "not-leased"
        return None

    def _agreeing(self, task: int) -> bool:
        first, *rest = self.outcomes[task].values()
        return all(self.agree(first, other) for other in rest)

    # -- settling verification

    def take_conflicts(self) -> dict[int, dict[str, R]]:
        """The conflicting tasks with their results by worker (each handed out once)."""
        with self._lock:
            taken = {t: dict(self.outcomes[t]) for t in sorted(self.conflicts)}
            self.conflicts.clear()
            return taken

    def orphans(self, alive: Collection[str], after_s: float = 0.0) -> list[int]:
        """Checks no alive worker may take: tasks with a result (for at least after_s), no
        holder, not complete."""
        with self._lock:
            now = self.clock()
            return [
                t
                for t in sorted(self.verify - self._done)
                if self.outcomes[t]
                and now - self._first_at.get(t, now) >= after_s
                and not self.leases[t]
                and not set(alive) - set(self.outcomes[t])
            ]

    def unreplayed(self) -> dict[int, dict[str, R]]:
        """Trusted tasks with a worker's result that the caller has not played yet, with
        their results by worker."""
        with self._lock:
            return {
                t: dict(self.outcomes[t])
                for t in sorted(self.trusted)
                if self.outcomes[t] and ARBITER not in self.outcomes[t]
            }

    def outcome_of(self, task: int) -> dict[str, R]:
        """The accepted results of task, by worker."""
        with self._lock:
            return dict(self.outcomes[task])

    def settle(self, task: int, result: R) -> dict[str, R]:
        """Record the caller's own result of task: it completes the task, ends a conflict and
        is the task's result. Returns the workers' results of task as it was settled: those
        that came while the caller played it, too, for the caller to judge."""
        with self._lock:
            self.outcomes[task][ARBITER] = result
            self.results[task] = result
            self._unlease_all(task)
            if task in self._fresh:
                self._fresh.remove(task)
                if not self._fresh:
                    self._drained_at = self.clock()
            self._update(task)
            self.conflicts.discard(task)
            self._lock.notify_all()
            return {w: r for w, r in self.outcomes[task].items() if w != ARBITER}

    def discard_worker(self, worker: str) -> int:
        """Forget every result and lease of worker in this job; how many results it had."""
        with self._lock:
            count = 0
            for task in range(self.num_tasks):
                self._unlease(task, worker)
                if self.outcomes[task].pop(worker, None) is not None:
                    count += 1
                    self._keep_standing(task)
            self._lock.notify_all()
            return count

    def _keep_standing(self, task: int) -> None:
        """After a result was discarded: keep the first one left, if any."""
        self.results.pop(task, None)
        for result in self.outcomes[task].values():
            self.results[task] = result
            break
        self._update(task)
        self._refresh(task)
        self.conflicts.discard(task)

    # -- departures and expiry

    def release_worker(self, worker: str) -> int:
        """Return every task leased to worker to the pool; how many there were."""
        with self._lock:
            tasks = [t for t, holders in self.leases.items() if worker in holders]
            for task in tasks:
                self._unlease(task, worker)
                self._refresh(task)
            self._requeued(len(tasks))
            return len(tasks)

    def revoke(self, task: int, worker: str) -> bool:
        """Take task back from worker (its result did not fit); whether worker held it."""
        with self._lock:
            if not 0 <= task < self.num_tasks or self._unlease(task, worker) is None:
                return False
            self._expired.setdefault(task, set()).add(worker)  # to others first, as on expiry
            self._refresh(task)
            self._requeued(1)
            return True

    def _expire(self) -> None:
        """Revoke the leases that have run out (caller holds the lock).

        The deadlines wait in a heap, so a claim costs O(log n) here, not a scan of every
        lease; an entry whose lease was dropped or renewed since is skipped.
        """
        now, count = self.clock(), 0
        while self._deadlines and self._deadlines[0][0] <= now:
            deadline, task, worker = heapq.heappop(self._deadlines)
            lease = self.leases[task].get(worker)
            if lease is None or lease.deadline != deadline:
                continue
            self._unlease(task, worker)
            self._expired.setdefault(task, set()).add(worker)
            self._refresh(task)
            count += 1
        self._requeued(count)

    def _requeued(self, count: int) -> None:
        if count:
            self.reassigned += count
            self._lock.notify_all()

    # -- progress

    def done(self) -> bool:
        """Whether every task is complete and no conflict is waiting to be settled."""
        with self._lock:
            return self._all_done()

    def _all_done(self) -> bool:
        return not self.conflicts and len(self._done) == self.num_tasks

    def wait(self, timeout: float) -> bool:
        """Block until the job is done or timeout passes, or a result needs the caller (a
        conflict, a trusted task's result), or tasks were settled, discarded or requeued;
        not on every accepted result (one wake-up a result cost the master's main thread)."""
        with self._lock:
            self._expire()
            if not self._all_done():
                self._lock.wait(timeout)
            return self._all_done()

    def ordered_results(self) -> list[R]:
        """Results in task order (only once done)."""
        with self._lock:
            if not self._all_done():
                raise RuntimeError(f"job {self.job_id}: {len(self._done)}/{self.num_tasks} done")
            return [self.results[t] for t in range(self.num_tasks)]

    def accepted(self) -> list[R]:
        """The results accepted so far, in the order they came (a copy taken under the lock,
        so another thread may submit meanwhile)."""
        with self._lock:
            return list(self.results.values())

    def progress(self) -> tuple[int, int, int]:
        """(done, leased, pending) counts of tasks."""
        with self._lock:
            done = len(self._done)
            leased = sum(bool(h) for t, h in self.leases.items() if t not in self._done)
            return done, leased, self.num_tasks - done - leased

    def pending_s(self) -> float:
        """Seconds from the board's creation until its last untouched task was granted (until
        now while some are left, or one came back): how long a worker that asks got work."""
        with self._lock:
            end = self.clock() if self._drained_at is None else self._drained_at
            return end - self._created

    def holders(self, task: int) -> list[str]:
        """Workers holding a lease on task now."""
        with self._lock:
            return list(self.leases[task])
