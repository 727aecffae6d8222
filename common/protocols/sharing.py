"""How a following worker shares its time among the runs it serves, free of any transport.

A following worker (``nsres worker --follow`` without ``--run``) serves every live run it
can, up to ``max_runs`` at once, one task batch at a time. Two rules make that fair:

**Which runs** (:func:`ranked`). When more runs are on offer than the worker has room for,
it takes them in the order of a hash of (worker id, run id, spec time): rendezvous
hashing. Each worker prefers its own runs, so a pool spreads evenly over more runs than
one worker holds, and a spec's ``created`` time buys it nothing: a spec that claims to be
the newest (``created = 1e12``) is ranked like any other.

**Which run next** (:class:`FairShare`): start-time fair queueing on the worker's time.
Each run has a tag, the seconds of this worker's time it has had (claims, episodes,
fetches, building its evaluator: all of a turn). The next turn goes to the run with the
smallest tag among the runs that may have pending tasks (ties: the one served least
recently). A turn whose claim found nothing makes the run wait, paced as a lone worker is
(``common.protocols.pacing``), until that wait ends or a new job of the run comes
(:meth:`FairShare.poke`). A run that joins, or comes back after waiting, starts at the tag
of the run last served, so idle time is never banked: it gets its turn next, but not a
burst to make up for the time it had nothing to do. With equal episode lengths this is
round-robin between the runs with pending tasks; with unequal ones each run gets an
equal share of the worker's time, so a run of long episodes, a master slow to answer or a
rogue that grants without end gets at most its share. Time a run cannot use goes to the
others (work-conserving): over a pool of W workers and R runs with pending tasks, each run
has about W / R workers.
"""

from __future__ import annotations

import hashlib
import itertools
import threading
from collections.abc import Iterable
from dataclasses import dataclass

from common.protocols.following import OfferT

__all__ = ["FairShare", "ranked"]


def ranked(offers: Iterable[OfferT], ident: str) -> list[OfferT]:
    """The offers in this worker's order of preference: a hash of (ident, run, created)."""

    def score(offer: OfferT) -> bytes:
        text = f"{ident}\0{offer.run}\0{offer.created!r}".encode()
        return hashlib.blake2b(text, digest_size=16).digest()

    return sorted(offers, key=score, reverse=True)


@dataclass
class _Run:
    """What the share knows of one run."""

    tag: float
    """Seconds of the worker's time the run has had (its start tag)."""
    ready_at: float
    """When the run may have pending tasks again (its next turn is due)."""
    waiting: bool = False
    """Its last turn found nothing to do."""
    last: int = -1
    """The number of its last turn (ties go to the run served least recently)."""


class FairShare:
    """Which of its runs a worker serves next; thread-safe (see the module's rules).

    Times are seconds on one monotonic clock, given by the caller.
    """

    def __init__(self) -> None:
        self._runs: dict[str, _Run] = {}
        self._virtual = 0.0
        """The tag of the run last chosen: where a joining or returning run starts."""
        self._turns = itertools.count()
        self._lock = threading.RLock()  # a signal handler may poke while the loop holds it

    def add(self, run: str, now: float) -> None:
        """A run to serve from now on; its first turn is due at once."""
        with self._lock:
            if run not in self._runs:
                self._runs[run] = _Run(self._virtual, now)

    def remove(self, run: str) -> None:
        """A run no longer served (over, gone, or the worker leaves)."""
        with self._lock:
            self._runs.pop(run, None)

    def runs(self) -> list[str]:
        """The runs served, in the order they were added."""
        with self._lock:
            return list(self._runs)

    def tag(self, run: str) -> float:
        """The seconds of the worker's time a run has had, as the share counts them."""
        with self._lock:
            return self._runs[run].tag

    def next(self, now: float) -> str | None:
        """The run to serve now: the smallest tag among those due; None if none is due."""
        with self._lock:
            due = [(name, run) for name, run in self._runs.items() if run.ready_at <= now]
            if not due:
                return None
            for _, run in due:
                if run.waiting:  # back from waiting: no credit for the time it had nothing
                    run.tag, run.waiting = max(run.tag, self._virtual), False
            name, chosen = min(due, key=lambda item: (item[1].tag, item[1].last))
            self._virtual, chosen.last = chosen.tag, next(self._turns)
            return name

    def turn(self, run: str, seconds: float, wait: float, now: float) -> None:
        """A turn of run took seconds; wait > 0: it found nothing, its next turn is due
        after wait (or a poke), else at once."""
        with self._lock:
            state = self._runs.get(run)
            if state is None:
                return  # removed during its turn
            state.tag += max(seconds, 0.0)
            state.ready_at = now + max(wait, 0.0)
            state.waiting = wait > 0

    def poke(self, run: str, now: float) -> None:
        """Something came for run (a new job, a status): its next turn is due now."""
        with self._lock:
            state = self._runs.get(run)
            if state is not None:
                state.ready_at = min(state.ready_at, now)

    def wait_s(self, now: float) -> float | None:
        """Seconds until some run is due (0: one is); None while there is no run."""
        with self._lock:
            if not self._runs:
                return None
            return max(0.0, min(run.ready_at for run in self._runs.values()) - now)
