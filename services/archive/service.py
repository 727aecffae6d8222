"""The archive replica's service: decodes the bus's messages, calls the ``Archive`` and its
``CatchUp`` (``common.protocols.catchup``), and encodes the answers. No zenoh here: the shell
in ``services.archive.main`` declares the queryables and hands each message to this class."""

from __future__ import annotations

import logging
import os
import queue
import threading
from collections.abc import Callable

import numpy as np

from common import wire
from common.protocols.catchup import CatchUp, ChainMismatch, MasterHead, records_end
from common.protocols.chain import Head
from common.storage.archive import Archive, ArchiveError, ArchiveFileError

log = logging.getLogger("nsres.archive")

NOVELTY_THREADS = max(2, min(4, os.cpu_count() or 2))
"""Novelty queries answered at once (the distance work runs in numpy and torch, GIL-free)."""

NOVELTY_BACKLOG = 1024
"""Novelty queries that may wait for a thread before more are answered busy. A worker has
one query out at a time, so this is about the workers one archive serves; the bus's byte
cap (BACKLOG_BYTES) bounds the memory they hold, and a query whose caller stopped waiting
is dropped. With 32, the load rig's 64 and 256 simulated workers got hundreds to thousands
of busy answers a generation, and their back-off halved the master's throughput."""

CATCH_UP_WAIT_S = 2.0
"""How long a novelty query for a version this replica lacks waits for the master's adds
before the replica fetches the missing records from its peers."""

FETCH_BYTES = wire.MAX_INFLATE // 2
"""Most unpacked BC bytes in one ArchiveRecords answer (at least one BC is always sent)."""

HEAD_WAIT_S = 1.0
"""How long one question to the master for its chain head waits (asked again while a
replica with records waits to check them)."""

REFUSED = (ArchiveFileError, ChainMismatch, ArchiveError, ValueError, wire.WireError)
"""What a query or an add may fail with (``ArchiveService._refused`` answers each)."""

Fetch = Callable[[int, int], list[tuple[str, wire.ArchiveRecords]]]
"""Asks every peer replica for its records from start before stop: (peer, answer) pairs
(``ArchiveBus.fetch_records``)."""


def no_peers(_start: int, _stop: int) -> list[tuple[str, wire.ArchiveRecords]]:
    """The fetch of a replica that has no peers to ask."""
    return []


def no_master() -> wire.ArchiveHead | None:
    """The master of a replica that has none to ask."""
    return None


class Unpacked:
    """The catch-up's fetch: each peer's answer, its BCs decoded once they fit the run's BC
    form (an answer with one that does not is dropped whole, before anything is inflated),
    so that what a catch-up holds before it checks the chain is bounded by that form. Until
    the form is known nothing is fetched."""

    def __init__(self, fetch: Fetch) -> None:
        self.fetch = fetch
        self.form: wire.BcForm | None = None
        """The run's BC form (None: its spec states none)."""
        self.known = threading.Event()
        """Set once the run's spec has said what its BCs look like (or that it does not)."""

    def __call__(self, start: int, stop: int) -> dict[str, list[np.ndarray]]:
        out: dict[str, list[np.ndarray]] = {}
        if not self.known.is_set():
            log.info("records %d-%d not fetched yet: the run's BC form is not known", start,
                     stop - 1)  # fmt: skip
            return out
        for peer, records in self.fetch(start, stop):
            try:
                self._fits(records, peer)
                out[peer] = [wire.unpack_bc(b) for b in records.bcs]
            except (wire.WireError, ValueError) as err:
                log.warning("peer replica %s sent records that are not the run's: %s", peer, err)
        return out

    def _fits(self, records: wire.ArchiveRecords, peer: str) -> None:
        """WireError unless every BC of the answer fits the run's form (once known)."""
        form = self.form
        if form is not None:
            for packed in records.bcs:
                form.check(packed, f"records from peer {peer}")


def stated_head(ask: Callable[[], wire.ArchiveHead | None]) -> MasterHead:
    """The catch-up's view of the master: its ArchiveHead answer as a chain Head."""

    def head() -> Head | None:
        answer = ask()
        return None if answer is None else Head(answer.size, answer.chain)

    return head


class ArchiveService:
    """Decodes queries, calls the ``Archive`` and its ``CatchUp``, and encodes answers."""

    def __init__(
        self,
        run: str,
        archive: Archive,
        readers: int = NOVELTY_THREADS,
        stopping: threading.Event | None = None,
        fetch: Fetch = no_peers,
        name: str = "",
        form: wire.BcForm | None = None,
        master: Callable[[], wire.ArchiveHead | None] = no_master,
    ) -> None:
        self.run, self.archive = run, archive
        self.peers = Unpacked(fetch)
        self.form_known = self.peers.known
        """Set once the run's spec has said what its BCs look like (or that it does not)."""
        self.set_form(form, known=form is not None)
        self.replica = CatchUp(archive, self.peers, CATCH_UP_WAIT_S, run, stated_head(master))
        self.name = name or "(unnamed)"
        self.stopping = stopping or threading.Event()
        self.failed = False
        """A write or fsync failed: the service stops, unanswered, to be restarted."""
        self.answered = 0
        """Novelty queries answered (with novelties, not refused)."""
        self._lock = threading.Lock()  # guards answered
        self._readers: queue.SimpleQueue[Archive] = queue.SimpleQueue()
        for _ in range(max(1, readers)):
            self._readers.put(Archive())

    def set_form(self, form: wire.BcForm | None, known: bool = True) -> None:
        """What the run's BCs look like (its spec says); a query's BCs, and the records
        fetched from peers, must fit it. None with ``known``: the spec states none."""
        self.form = self.peers.form = form
        if known:
            self.form_known.set()

    def on_novelty(self, query: wire.NoveltyQuery) -> wire.NoveltyReply | wire.Error | None:
        """KNN and LID of the query BCs against snapshot ``query.version`` (thread-safe)."""
        if not self.form_known.is_set():
            reason = f"{wire.BUSY}: the archive waits for the master's spec of run {self.run}"
            return wire.Error(run=self.run, reason=reason)
        reader = self._readers.get()  # one per serving thread: never shared by two queries
        try:
            if self.form is not None:  # before anything is computed
                for packed in query.bcs:
                    self.form.check(packed, "novelty query")
            bcs = [wire.unpack_bc(b) for b in query.bcs]
            self.reach(query.version)
            self._refresh(reader)
            knn, lid = reader.novelty(bcs, query.k, query.version, query.exclude, query.lid_clip)
        except REFUSED as err:
            return self._refused(err, "novelty query")
        finally:
            self._readers.put(reader)
        with self._lock:
            self.answered += 1
            first = self.answered == 1
        if first:
            log.info("replica %s answers novelty queries (the first for version %d)",
                     self.name, query.version)  # fmt: skip
        return wire.NoveltyReply(run=self.run, version=query.version, knn=knn, lid=lid)

    def reach(self, version: int) -> None:
        """Return once this replica holds ``version`` BCs proven the master's: wait for adds,
        then fetch from peers; ArchiveError if neither brings it there (never answer from
        fewer BCs, nor from records the master's chain does not vouch for)."""
        if not self.replica.reach(version):
            held = len(self.archive)
            if held >= version:
                raise ArchiveError(
                    f"archive version {version}: the master has not vouched for this replica's"
                    f" records beyond {self.replica.verified} (size {held})"
                )
            raise ArchiveError(
                f"archive version {version} does not exist (size {held}, and no peer replica"
                " holds more of the master's chain)"
            )

    def _refresh(self, reader: Archive) -> None:
        """Give a reader the BCs the durable archive has acknowledged since its last query."""
        bcs = self.archive.bcs  # only appended to: entries below its length are final
        for index in range(len(reader), len(bcs)):
            reader.add(index, bcs[index])

    def on_add(self, add: wire.ArchiveAdd) -> wire.ArchiveAck | wire.Error | None:
        """Record a promoted BC durably, then acknowledge it.

        An add that skips ahead first fetches the records in between from the peers. A failed
        write or fsync is not answered at all: the service stops (exit 1), the master keeps
        asking, and a restarted archive rereads the file and takes the add.
        """
        try:
            bc = wire.unpack_bc(add.bc)
            added, size = self.replica.add(add.index, bc, add.chain)
        except REFUSED as err:
            return self._refused(err, f"archive add at index {add.index}")
        if added:
            log.info(
                "recorded BC %d (generation %d, parent %d, %s)",
                add.index,
                add.generation,
                add.parent,
                "x".join(map(str, bc.shape)),
            )
        return wire.ArchiveAck(run=self.run, index=add.index, size=size, duplicate=not added)

    def _refused(self, err: Exception, what: str) -> wire.Error | None:
        """The answer to a query or add that failed with err: none after a failed write
        (the service stops), a refusal naming the folder for records that are not the
        master's, else a one-line refusal of what was asked."""
        if isinstance(err, ArchiveFileError):
            self.stop_after(err)
            return None
        if isinstance(err, ChainMismatch):
            return self.refuse_folder(err)
        log.warning("rejected %s: %s", what, err)
        return wire.Error(run=self.run, reason=str(err))

    def stop_after(self, err: ArchiveFileError) -> None:
        """A failed write or fsync: answer nothing and stop, so that a restart rereads the file."""
        if self.archive.stopped is None:
            raise err
        self.failed = True
        self.stopping.set()
        log.error("stopping, so that a restart rereads the file: %s", err)

    def refuse_folder(self, err: ChainMismatch) -> wire.Error:
        """This replica's records are not the master's: say so in one line, naming the
        folder, and stop (exit code 1); the refusal is the add's or query's answer."""
        where = self.archive.path.parent if self.archive.path is not None else "(in memory)"
        reason = (
            f"archive folder {where} does not hold run {self.run}'s archive: {err}; move it"
            " away (a replica started without it fetches every record from its peers)"
        )
        if not self.failed:
            log.error("%s", reason)
        self.failed = True
        self.stopping.set()
        return wire.Error(run=self.run, reason=reason)

    def start(self, stopping: threading.Event) -> int:
        """Check the records loaded against the master's chain and fetch what the peers hold
        past them (waiting for the master while there are records to check); how many came.

        ChainMismatch if the folder holds records that are not the master's.
        """
        noted = False
        while True:
            fetched = self.replica.catch_up(from_scratch=True)
            unchecked = len(self.archive) > self.replica.verified
            if fetched is not None or not unchecked or stopping.is_set():
                return fetched or 0
            if not noted:
                log.info("replica %s: waiting for the master of run %s to state its archive"
                         " chain, to check the %d BCs of %s", self.name, self.run,
                         len(self.archive), self.archive.path)  # fmt: skip
                noted = True
            stopping.wait(HEAD_WAIT_S)

    def on_records(self, fetch: wire.ArchiveFetch) -> wire.ArchiveRecords:
        """The records a peer replica asks for, from ``fetch.start`` on (before ``fetch.stop``),
        within FETCH_BYTES."""
        bcs = self.archive.bcs  # only appended to: entries below its length are final
        size = len(bcs)
        stop = min(size, fetch.start + wire.MAX_FETCH_BCS)
        if fetch.stop is not None:
            stop = min(stop, fetch.stop)
        end = records_end(bcs, fetch.start, stop, FETCH_BYTES)
        packed = tuple(wire.pack_bc(np.asarray(bc)) for bc in bcs[fetch.start : end])
        return wire.ArchiveRecords(run=self.run, start=fetch.start, size=size, bcs=packed)

    def on_info(self) -> wire.ArchiveInfo:
        """Archive size and where it lives."""
        with self._lock:
            answered = self.answered
        return wire.ArchiveInfo(
            run=self.run, size=len(self.archive), path=str(self.archive.path or ""),
            answered=answered,
        )  # fmt: skip


def start(service: ArchiveService, stopping: threading.Event) -> int | None:
    """The replica's start (service.start); None when it must stop instead."""
    try:
        return service.start(stopping)
    except ArchiveFileError as err:
        service.stop_after(err)
    except ChainMismatch as err:
        service.refuse_folder(err)
    return None
