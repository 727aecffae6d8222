"""When a worker is done with its run, and which run it serves next, free of any transport.

One run (:class:`RunWatch`). A worker serves its run until it is told to stop, the run is
over, or (following) its master has left. A ``done`` status is believed only once the
master's job/current says the run is over, or no master serves the run any more: a forged
one must not make the worker drop a grant in flight (the master's leave does). A following
worker takes its master as gone when the master's last liveliness token goes (a crash, a
restart, a lost router), when no master answers for the run as it fetches the job, when
job/current says "run over" while it holds no job (a run joined in its master's last
second), or after ``UNANSWERED_LIMIT`` claims in a row with no answer and no verdict (a
router may route queries to a master that has gone for a while). A master also leaves
right after its last generation, often before its done status arrives: a done status, then
the leave, is the end of the run. A worker that does not follow waits for its master to come
back (``--resume``), but should it miss the done status (a brief disconnect as the run
ended) it would wait for ever: once its master has been away for ``MASTER_GRACE_S`` (its
token gone, or its claims unanswered), it asks whether the run is over, and leaves it if
so, or if no master serves it any more.

Run after run (:class:`Itinerary`). A worker drops everything it held for a run that
ended. A run whose master said, to this worker, that it is over is never joined again, nor
a run this worker refused; a master that comes back (``--resume``) makes a new spec, and is
joined. The runs on offer come newest first (by their spec's ``created``): a worker without
``--follow`` joins the newest one; a following worker serves all of them at once, ranked
and shared by :mod:`common.protocols.sharing`, and leaves only when told to stop. A worker
pinned to one run leaves when that run ends (following: it waits for its master to return).
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

__all__ = ["MASTER_GRACE_S", "UNANSWERED_LIMIT", "Itinerary", "RunEnd", "RunWatch"]

UNANSWERED_LIMIT = 3
"""Claims in a row without an answer after which a following worker takes its master as gone."""

MASTER_GRACE_S = 600.0
"""How long a worker that does not follow waits for an absent master (a restart with
``--resume``) before it asks whether the run is over: the master's default task lease,
after which the master would have handed the worker's tasks to others anyway."""


class RunEnd(enum.StrEnum):
    """Why a worker stopped serving a run."""

    DONE = "the run is over"
    MASTER_LEFT = "its master left"
    """While following: its liveliness token went, or it stopped answering (else: for
    ``grace_s``). A master also leaves right after its last generation, often before its
    done status arrives."""
    STOPPED = "told to stop"


@dataclass
class RunWatch:
    """What one worker knows of whether its run goes on; thread-safe.

    The bus's callbacks (statuses, the master's liveliness) and the worker's loop (its
    queries' answers) feed it; :meth:`end` is the verdict.
    """

    follow: bool
    """Whether the worker follows (its master leaving ends the run for it)."""
    stopped: Callable[[], bool] = lambda: False
    """Whether the worker has been told to stop."""
    masters: set[str] = field(default_factory=set, init=False)
    """The run's masters alive now, by liveliness token."""
    master_left: bool = field(default=False, init=False)
    """No master of the run is alive any more (following only)."""
    done: bool = field(default=False, init=False)
    """The master confirmed that the run is over."""
    done_said: bool = field(default=False, init=False)
    """A status said the run is over; believed once the master confirms it."""
    unanswered: int = field(default=0, init=False)
    """Claims in a row that got no answer (following only)."""
    grace_s: float = MASTER_GRACE_S
    """Not following: how long the master may be away before the worker asks about the run."""
    clock: Callable[[], float] = time.monotonic
    away_since: float | None = field(default=None, init=False)
    """Not following: since when the master has been away (its last token gone, or claims
    unanswered); None while it is there."""
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    # -- the verdict

    def end(self) -> RunEnd | None:
        """Why the worker is done with its run, or None while it serves it."""
        with self._lock:
            if self.stopped():
                return RunEnd.STOPPED
            if self.done or (self.master_left and self.done_said):  # said done, then left
                return RunEnd.DONE
            return RunEnd.MASTER_LEFT if self.master_left else None

    def done_unchecked(self) -> bool:
        """Whether a done status waits to be checked with the master (before any claim)."""
        with self._lock:
            return self.done_said

    def cancels(self, claim: bool = False) -> bool:
        """Whether a query about to be sent should not wait at all: the run is over for the
        worker, or (for a claim) a done status waits to be checked first."""
        return self.end() is not None or (claim and self.done_unchecked())

    # -- a done status and its check

    def status_done(self) -> None:
        """A status says the run is over: the worker checks with the master before leaving."""
        with self._lock:
            self.done_said = True

    def done_checked(self, over: bool | None) -> bool:
        """The master's word on a done status (over, still serving, or no answer: None);
        whether the status was false."""
        with self._lock:
            if over is None:
                return False  # no answer (or the master left as we asked): ask again
            self.done_said = False
            self.done = self.done or over
            return not over

    # -- the master

    def master_seen(self, ident: str, alive: bool) -> bool:
        """A master of the run came or went; whether that was the last one and the worker
        follows (the worker's query in flight then stops waiting; else its grace starts)."""
        with self._lock:
            (self.masters.add if alive else self.masters.discard)(ident)
            if alive:
                self.away_since = None
            if alive or self.masters:
                return False
            if not self.follow:
                self._away()
                return False
            self.master_left = True
            return True

    def _away(self) -> None:
        """The master is away from now on, unless it was already (lock held)."""
        if self.away_since is None:
            self.away_since = self.clock()

    def away_s(self) -> float:
        """Seconds the master has been away (not following; 0 while it is there)."""
        with self._lock:
            return 0.0 if self.away_since is None else self.clock() - self.away_since

    def overdue(self) -> bool:
        """Not following: whether the master has been away for grace_s, and the worker should
        ask whether the run is over."""
        return not self.follow and self.away_s() >= self.grace_s and self.end() is None

    def away_checked(self, over: bool | None) -> bool:
        """The answer to that (None: none): whether the run ends for the worker, because
        the run is over, no master serves it, or none answers and no token is left. A master
        that serves a job is back; one with a token that says nothing gets another grace."""
        with self._lock:
            if over or (over is None and not self.masters):
                self.master_left = True
                return True
            self.away_since = None if over is False else self.clock()
            return False

    def fetching(self) -> bool:
        """The worker is about to fetch the master's job: whether to check first that a
        master answers for the run (following only)."""
        return self.follow

    def unreachable(self) -> None:
        """No master answers for the run (its token may have gone before it was watched)."""
        with self._lock:
            self.master_left = True

    def fetched(self, holds_job: bool, over: bool | None) -> None:
        """The master's job/current answered (over: "run over"; None: no answer): a
        following worker that holds no job leaves a run its master says is over."""
        if self.follow and not holds_job and over:
            self.unreachable()

    def claim_answered(self) -> None:
        """A claim got an answer (a grant or a refusal): the master is there."""
        with self._lock:
            self.unanswered = 0
            self.away_since = None

    def claim_unanswered(self) -> bool:
        """A claim got no answer: whether to ask the master if the run is over (following;
        else the master is away, see overdue)."""
        with self._lock:
            if not self.follow:
                self._away()
                return False
            self.unanswered += 1
        return True

    def master_checked(self, over: bool | None) -> None:
        """The answer to that (None: none): over, or UNANSWERED_LIMIT claims in a row with
        neither an answer nor a verdict, and the master counts as gone (a master alive after
        all is found again by discovery)."""
        with self._lock:
            if over or (over is None and self.unanswered >= UNANSWERED_LIMIT):
                self.master_left = True


class Offer(Protocol):
    """A run on offer: its id and its spec's time (a wire Spec is one)."""

    @property
    def run(self) -> str: ...

    @property
    def created(self) -> float: ...


OfferT = TypeVar("OfferT", bound=Offer)


@dataclass
class Itinerary:
    """The runs one worker serves in turn: which to try next, and whether to go on."""

    follow: bool
    """Serve run after run (else: leave once the first one ends)."""
    over: set[tuple[str, float]] = field(default_factory=set)
    """Runs (id, spec time) whose master said, to this worker, that they are over, and runs
    this worker refused."""

    def candidates(self, offers: Iterable[OfferT]) -> list[OfferT]:
        """The runs on offer worth asking about, newest first (none said to be over)."""
        newest = sorted(offers, key=lambda offer: offer.created, reverse=True)
        return [offer for offer in newest if (offer.run, offer.created) not in self.over]

    def refuse(self, offer: Offer) -> bool:
        """This worker will not serve the run of offer (its spec asks too much): never ask
        about it again. True the first time, so the reason is said once."""
        seen = (offer.run, offer.created) in self.over
        self.over.add((offer.run, offer.created))
        return not seen

    def ended(self, offer: Offer, end: RunEnd) -> bool:
        """The worker's run ended: whether to look for the next run."""
        if end == RunEnd.DONE:
            self.over.add((offer.run, offer.created))
        return self.follow and end != RunEnd.STOPPED
