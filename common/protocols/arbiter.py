"""Whom the master believes, free of any transport: the verification arbiter.

Tasks go only to workers that are alive (the caller reports each arrival and departure) and
have not been caught lying. With a verify fraction f > 0, a random f of each job's tasks is
played by two different workers (:meth:`Arbiter.board` marks them on the job's
:class:`~common.protocols.taskboard.TaskBoard`). A checked task whose two results disagree
(a conflict), and a check that no other eligible worker can take (an orphan), are replayed
by the caller itself (:meth:`Arbiter.replays`). :meth:`Arbiter.settle` records that replay
as the truth; every worker whose result differs from it is distrusted: its results of the
job are dropped and it gets no more tasks this run.

Results are opaque values compared by ``agree`` (bit for bit), so this module knows
nothing of the wire.
"""

from __future__ import annotations

import operator
import random
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

from common.protocols.taskboard import ARBITER, TaskBoard

__all__ = ["Arbiter", "Replay", "Verdict", "pick_verified"]

R = TypeVar("R")


def pick_verified(count: int, fraction: float, rng: random.Random | None = None) -> frozenset[int]:
    """A random (unpredictable) fraction of count tasks: f·count of them on average."""
    if fraction <= 0.0 or count == 0:
        return frozenset()
    rng = rng or random.SystemRandom()
    expected = fraction * count
    picked = int(expected) + (rng.random() < expected - int(expected))
    return frozenset(rng.sample(range(count), min(picked, count)))


@dataclass(frozen=True)
class Replay(Generic[R]):
    """A task the caller must play itself, with the workers' results of it so far."""

    task: int
    results: dict[str, R]
    first_orphan: bool = False
    """True for the run's first check that no other worker took (worth a word to the user)."""


@dataclass(frozen=True)
class Verdict(Generic[R]):
    """What the caller's replay of one checked task says of the workers' results."""

    task: int
    truth: R
    results: dict[str, R]
    """The workers' results of the task, by worker (in name order)."""
    liars: tuple[str, ...]
    """Workers whose result differs from the truth: now distrusted."""
    dropped: dict[str, int]
    """How many results of the job each liar lost."""

    @property
    def disputed(self) -> bool:
        """Whether results of two or more workers were compared."""
        return len(self.results) > 1

    @property
    def workers(self) -> list[str]:
        """The workers whose results were checked, in name order."""
        return list(self.results)

    @property
    def honest(self) -> list[str]:
        """The checked workers whose result agrees with the truth, in name order."""
        return [w for w in self.results if w not in self.liars]


class Arbiter(Generic[R]):
    """The run's live and distrusted workers, and the verdicts on checked tasks; thread-safe."""

    def __init__(
        self,
        agree: Callable[[R, R], bool] = operator.eq,
        fraction: float = 0.0,
        rng: random.Random | None = None,
        trusted: float = 0.0,
    ) -> None:
        self.agree = agree
        """Whether two results of one task are the same (bit for bit)."""
        self.fraction = fraction
        """The share of each job's tasks played by a second worker."""
        self.trusted = trusted
        """The share of each job's tasks the caller replays itself, whoever played them."""
        self.mismatches = 0
        """Workers caught so far with a result that differs from the caller's replay."""
        self._rng = rng
        self._alive: set[str] = set()
        self._banned: set[str] = set()
        self._eligible: frozenset[str] = frozenset()  # _alive - _banned, kept up to date
        self._orphans_seen = False
        self._lock = threading.Lock()

    # -- workers

    def joined(self, worker: str) -> None:
        """A worker came alive (its liveliness token appeared)."""
        with self._lock:
            self._alive.add(worker)
            self._eligible = frozenset(self._alive - self._banned)

    def left(self, worker: str) -> None:
        """A worker went away (its liveliness token disappeared)."""
        with self._lock:
            self._alive.discard(worker)
            self._eligible = frozenset(self._alive - self._banned)

    def alive(self) -> frozenset[str]:
        """The workers alive now, distrusted ones included."""
        with self._lock:
            return frozenset(self._alive)

    def eligible(self) -> frozenset[str]:
        """Workers that may take tasks now: alive and not distrusted (asked on every claim:
        kept as a set that changes only when a worker comes, goes or is banned)."""
        return self._eligible

    def banned(self) -> frozenset[str]:
        """Workers caught with a wrong result: they get no more tasks this run."""
        with self._lock:
            return frozenset(self._banned)

    # -- verification

    def board(
        self, job_id: int, num_tasks: int, lease_s: float, backup_after_s: float
    ) -> TaskBoard[R]:
        """A job's task board, with a random fraction of its tasks to be checked."""
        return TaskBoard(
            job_id,
            num_tasks,
            lease_s,
            verify=pick_verified(num_tasks, self.fraction, self._rng),
            trusted=pick_verified(num_tasks, self.trusted, self._rng),
            agree=self.agree,
            backup_after_s=backup_after_s,
        )

    def replays(self, board: TaskBoard[R], after_s: float) -> Iterator[Replay[R]]:
        """The tasks the caller must replay: the conflicts, the trusted checks that have a
        worker's result, then the orphans.

        Lazy on purpose: the orphans (checks no eligible worker can take, with a result
        for at least after_s) are looked for only once every conflict yielded has been
        settled, since a verdict may distrust a worker and drop its results.
        """
        for task, results in board.take_conflicts().items():
            yield Replay(task, results)
        for task, results in board.unreplayed().items():
            yield Replay(task, results)
        orphans = board.orphans(self.eligible(), after_s)
        for task in orphans:
            first, self._orphans_seen = not self._orphans_seen, True
            yield Replay(task, board.outcome_of(task), first)

    def settle(self, board: TaskBoard[R], task: int, results: dict[str, R], truth: R) -> Verdict[R]:
        """Record the caller's replay as the truth of task; distrust every worker it refutes:
        of ``results`` (what the replay was asked for) and of the results that came while the
        caller played it."""
        everyone = results | board.settle(task, truth)
        checked = {w: everyone[w] for w in sorted(everyone) if w != ARBITER}
        liars = tuple(w for w, result in checked.items() if not self.agree(result, truth))
        dropped = {w: self._distrust(board, w) for w in liars}
        return Verdict(task, truth, checked, liars, dropped)

    def _distrust(self, board: TaskBoard[R], worker: str) -> int:
        """Give worker no more tasks and drop its results of this job; how many it had."""
        with self._lock:
            self._banned.add(worker)  # first: no new grant between the two steps
            self._eligible = frozenset(self._alive - self._banned)
        count = board.discard_worker(worker)
        with self._lock:
            self.mismatches += 1
        return count
