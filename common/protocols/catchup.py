"""Catch-up of one archive replica from its peers, free of any transport.

Several replicas may hold one run's archive (docs/deploy.md, "Archive replicas"), and each
must write the same records in the same order, each once. A replica that starts late or
restarts fetches from its peers the records it lacks before it answers novelty queries; an
add that skips ahead of it first fetches the records in between; a novelty query for a
version it does not hold yet waits briefly for the master's adds, then fetches. If it still
holds fewer BCs than the query's version, :meth:`CatchUp.reach` says so and the caller
refuses the query: a replica never answers from an older snapshot (eqs. 5 and 6 are scored
against the generation's whole snapshot).

:class:`CatchUp` is the replica's one writer: every add and every fetched record goes
through it, one at a time, under its lock. It reaches the peers through a fetch callable
(the service passes the bus query) and appends to any store that is an idempotent,
append-only list by index, such as ``common.storage.archive.Archive`` (this layer sits
below the storage, so it names only the two methods it uses: :class:`Store`).
:func:`records_end` is the answering peer's side: how many records one answer carries.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

__all__ = ["CatchUp", "PeerFetch", "Store", "records_end"]

log = logging.getLogger("nsres.archive")

PeerFetch = Callable[[int], Sequence[Sequence[np.ndarray]]]
"""What the peers hold from an index on: one answer per peer that answered (maybe none),
each its BCs from that index on, in index order (empty from a peer that holds no more)."""


class Store(Protocol):
    """An append-only list of BCs whose ``add`` is idempotent by index (the Archive)."""

    def __len__(self) -> int:
        """How many BCs it holds."""
        ...

    def add(self, index: int, bc: np.ndarray) -> bool:
        """Append bc at index (durably); False for a duplicate, an error if index skips ahead."""
        ...


class CatchUp:
    """One replica's store kept in step with its peers: its only writer; thread-safe."""

    def __init__(self, store: Store, fetch: PeerFetch, wait_s: float) -> None:
        self.store, self.fetch = store, fetch
        self.wait_s = wait_s
        """How long :meth:`reach` waits for adds before it fetches from the peers."""
        self._grown = threading.Condition(threading.Lock())  # every write holds it

    def add(self, index: int, bc: np.ndarray) -> tuple[bool, int]:
        """Append bc at index, first fetching any records it skips; (added, size after).

        The store's error for an index that still skips ahead (no peer held the gap)
        propagates, with nothing written at index.
        """
        with self._grown:
            if index > len(self.store):
                self._fill_to(index)
            added = self.store.add(index, bc)
            size = len(self.store)
            self._grown.notify_all()
        return added, size

    def reach(self, version: int) -> bool:
        """Whether the store holds ``version`` BCs after waiting for adds, then fetching."""
        with self._grown:
            if self._grown.wait_for(lambda: len(self.store) >= version, self.wait_s):
                return True
        self.catch_up()
        return len(self.store) >= version

    def catch_up(self) -> int:
        """Fetch from the peers every record they hold past ours; how many came."""
        fetched = 0
        with self._grown:
            while (got := self._fetch_once()) > 0:
                fetched += got
        return fetched

    def _fill_to(self, index: int) -> None:
        """Fetch from the peers the records below index that the store lacks (lock held)."""
        before = len(self.store)
        while len(self.store) < index and self._fetch_once() > 0:
            pass
        log.info("add %d skipped ahead of %d BCs: fetched %d from peer replicas", index,
                 before, len(self.store) - before)  # fmt: skip

    def _fetch_once(self) -> int:
        """Append the longest run of records one peer sends from our size on (lock held)."""
        start = len(self.store)
        answers = [bcs for bcs in self.fetch(start) if bcs]
        if not answers:
            return 0
        best = max(answers, key=len)  # the first of the longest, as the peers answered
        for offset, bc in enumerate(best):
            self.store.add(start + offset, bc)
        self._grown.notify_all()
        return len(best)


def records_end(bcs: Sequence[np.ndarray], start: int, stop: int, budget: int) -> int:
    """End of the BCs from start (before stop) that one answer to a peer sends: those that
    fit in budget bytes, and always at least one if start < stop."""
    end = start
    while end < stop:
        budget -= bcs[end].nbytes
        if budget < 0 and end > start:
            break
        end += 1
    return end
