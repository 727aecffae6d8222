"""Catch-up of one archive replica from its peers, checked against the master's chain, free
of any transport.

Several replicas may hold one run's archive (docs/deploy.md, "Archive replicas"), and each
must write the same records in the same order, each once. Every record a replica takes must
extend the master's hash chain (``common.protocols.chain``): the master states h_i with each
add of index i, and answers with its head (n, h_n) when asked (the ``master`` callable). So:

- an add of index i is taken only if this replica's first i records have head h_i; if they
  do not, its own records are not the master's (a stale or altered folder) and
  :class:`ChainMismatch` says so;
- records fetched from a peer are kept in memory until they reach a head the master stated,
  and only then appended durably; a peer whose records do not reach it (forged, altered or
  endless) is passed over, and no fetch goes past what the master says exists;
- a replica answers a novelty query only from records proven to be the master's
  (:attr:`CatchUp.verified`), never from fewer BCs than the query's version: it waits
  briefly for the master's adds, then fetches, and else :meth:`CatchUp.reach` says no.

:class:`CatchUp` is the replica's one writer: every add and every fetched record goes
through it, one at a time, under its lock. It reaches the peers through a fetch callable
(the service passes the bus query) and appends to any store that is an idempotent,
append-only list by index, such as ``common.storage.archive.Archive`` (this layer sits below
the storage, so it names only what it uses: :class:`Store`). :func:`records_end` is the
answering peer's side: how many records one answer carries.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import numpy as np

from common.protocols.chain import Chain, Head

__all__ = ["CatchUp", "ChainMismatch", "MasterHead", "PeerFetch", "Store", "records_end"]

log = logging.getLogger("nsres.archive")

PeerFetch = Callable[[int, int], Mapping[str, Sequence[np.ndarray]]]
"""What the peers hold from start (before stop): for each peer that answered (maybe none),
its BCs from start on, in index order (maybe fewer, or none from a peer that holds no more)."""

MasterHead = Callable[[], Head | None]
"""The master's head (n, h_n) as it answers now; None if no master answered."""


def no_master() -> Head | None:
    """The master of a replica that has none to ask."""
    return None


class ChainMismatch(ValueError):
    """This replica's own records are not the master's: its folder is stale or altered."""


class Store(Protocol):
    """An append-only list of BCs whose ``add`` is idempotent by index (the Archive)."""

    @property
    def bcs(self) -> Sequence[np.ndarray]:
        """The BCs held, in index order."""
        ...

    def __len__(self) -> int:
        """How many BCs it holds."""
        ...

    def add(self, index: int, bc: np.ndarray) -> bool:
        """Append bc at index (durably); False for a duplicate, an error if index skips ahead."""
        ...


class CatchUp:
    """One replica's store kept in step with the master's chain and its peers: its only
    writer; thread-safe."""

    def __init__(
        self,
        store: Store,
        fetch: PeerFetch,
        wait_s: float,
        run: str,
        master: MasterHead = no_master,
    ) -> None:
        self.store, self.fetch, self.master = store, fetch, master
        self.wait_s = wait_s
        """How long :meth:`reach` waits for adds before it fetches from the peers."""
        self.chain = Chain(run, list(store.bcs))
        self.verified = 0
        """How many leading records are proven the master's (they reach a head it stated)."""
        self._grown = threading.Condition(threading.Lock())  # every write holds it

    def add(self, index: int, bc: np.ndarray, prior: bytes) -> tuple[bool, int]:
        """Append bc at index if the master's h_index is ``prior``, first fetching any
        records it skips; (added, size after).

        ChainMismatch if this replica's records below index+1 are not the master's. The
        store's error for an index that still skips ahead (no peer held the gap) propagates,
        with nothing written at index.
        """
        stated = Head(index, prior)
        with self._grown:
            if index > len(self.store):
                self._fill(stated)
            self._check(stated)
            if index < len(self.chain) and self.chain.heads[index + 1] != self.chain.after(
                index, [bc]
            ):
                raise ChainMismatch(f"its record {index} is not the one the master adds")
            added = self.store.add(index, bc)
            if added:
                self.chain.extend(bc)
            self.verified = max(self.verified, index + 1)
            self._grown.notify_all()
            return added, len(self.store)

    def reach(self, version: int) -> bool:
        """Whether ``version`` leading records are proven the master's after waiting for
        adds, then asking the master and fetching from the peers."""
        with self._grown:
            if self._grown.wait_for(lambda: self.verified >= version, self.wait_s):
                return True
        self.catch_up()
        return self.verified >= version

    def catch_up(self, from_scratch: bool = False) -> int | None:
        """Reach the master's head: check the records held against it, fetch (verified)
        what the peers hold past them; how many came (None: no master answered).
        ChainMismatch if the records held are not the master's, and with ``from_scratch``
        also when a peer's records from index 0 reach the head that they do not."""
        head = self.master()
        if head is None:
            return None
        with self._grown:
            fetched = self._reach_head(head)
            if fetched or head.size <= len(self.store) or not from_scratch:
                return fetched
            if len(self.store) == 0:
                return 0
            if self._segment(0, head) is not None:
                raise ChainMismatch(
                    f"a peer's records reach the master's head at {head.size} and its"
                    f" {len(self.store)} records do not extend to it"
                )
            return 0

    def _check(self, stated: Head) -> None:
        """ChainMismatch if the records held cover stated.size but not its head (lock held)."""
        if stated.size > len(self.chain):
            return
        if not self.chain.holds(stated):
            raise ChainMismatch(
                f"its first {stated.size} records do not have the head the master states"
            )
        self.verified = max(self.verified, stated.size)

    def _reach_head(self, head: Head) -> int:
        """Check the records against head, then append peers' records that reach it (lock
        held); how many were appended."""
        self._check(head)
        start = len(self.store)
        if head.size <= start:
            return 0
        records = self._segment(start, head)
        if records is None:
            log.warning("no peer replica holds records %d-%d of the master's chain; this"
                        " replica holds %d", start, head.size - 1, start)  # fmt: skip
            return 0
        self._append(start, records)
        return len(records)

    def _fill(self, stated: Head) -> None:
        """Fetch the records below stated.size that the store lacks, verified (lock held)."""
        before = len(self.store)
        records = self._segment(before, stated)
        if records is not None:
            self._append(before, records)
        log.info("add %d skipped ahead of %d BCs: fetched %d from peer replicas", stated.size,
                 before, len(self.store) - before)  # fmt: skip

    def _append(self, start: int, records: list[np.ndarray]) -> None:
        """Append records verified against the master's chain, durably (lock held)."""
        for offset, bc in enumerate(records):
            self.store.add(start + offset, bc)
            self.chain.extend(bc)
        self.verified = max(self.verified, len(self.store))
        self._grown.notify_all()

    def _segment(self, start: int, head: Head) -> list[np.ndarray] | None:
        """Records start..head.size-1 from the first peer whose records, chained onto the
        first ``start`` records held, reach head; None if no peer's do (lock held)."""
        answers = self.fetch(start, head.size)
        for peer in sorted(answers, key=lambda p: -len(answers[p])):  # the longest first
            records = self._follow(peer, start, head.size, answers[peer])
            if records is None:
                log.info("peer replica %s holds fewer than the master's %d records", peer,
                         head.size)  # fmt: skip
            elif self.chain.after(start, records) == head.value:
                return records
            else:
                log.warning("peer replica %s: its records %d-%d do not reach the master's head"
                            " (forged, altered or of another run); none kept", peer, start,
                            head.size - 1)  # fmt: skip
        return None

    def _follow(
        self, peer: str, start: int, stop: int, first: Sequence[np.ndarray]
    ) -> list[np.ndarray] | None:
        """One peer's records from start to stop, asking it again for the rest; None if it
        stops short (never more than stop - start, whatever it sends)."""
        records = list(first[: stop - start])
        while records and start + len(records) < stop:
            more = self.fetch(start + len(records), stop).get(peer, ())
            if not more:
                return None
            records.extend(more[: stop - start - len(records)])
        return records if len(records) == stop - start else None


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
