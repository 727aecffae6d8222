"""Archive service: one replica of a Zenoh storage of BCs that answers novelty queries
(eqs. 5 and 6).

It learns the run from the master's spec (or ``--run``), opens its archive.bin
(``<data>/<run>/archive/``, or ``archive-NAME/`` for ``--replica NAME``), reloading every BC
recorded before a restart, and serves four queryables: novelty against a versioned snapshot,
add (acknowledged only after the BC is on disk), info, and records (peer replicas catching up
fetch from it). The maths and the storage are ``common.storage.archive``.

Replicas. Several replicas may serve one run; each holds the whole archive. The master sends
every add to all of them and counts it done once every live replica (liveliness token) has
acknowledged it, so each replica writes the same records in the same order. At start a
replica fetches from its peers the records it lacks, and only then declares its token and its
novelty queryable; an add that skips ahead of it, or a novelty query for a version it does
not hold yet, makes it wait briefly for the master's adds and then fetch from its peers. A
replica never answers from a smaller snapshot than the query's version: it refuses instead.
That protocol is ``common.protocols.catchup``; this service feeds it the decoded messages.

Novelty queries are answered on NOVELTY_THREADS threads at once, each with its own in-memory
reader of the archive (the same BC arrays; its own search index), brought up to date before
each query; adds go to the durable archive one at a time. At most NOVELTY_BACKLOG queries wait
for a thread: beyond that a query is answered ``busy``, and a query whose caller has stopped
waiting is dropped unanswered (``common.bus``).
"""

from __future__ import annotations

import functools
import logging
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zenoh

from common import wire
from common.algorithm.tasks import Phase
from common.bus import MAX_ARRAYS_PAYLOAD, ArchiveBus, ObserverBus, limit_rx, open_session
from common.config import Config
from common.protocols.catchup import CatchUp, PeerFetch, records_end
from common.storage.archive import Archive, ArchiveError, ArchiveFileError, replica_dir
from services.signals import Shutdown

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

Fetch = Callable[[int], list[wire.ArchiveRecords]]
"""Asks every peer replica for its records from an index on (``ArchiveBus.fetch_records``)."""


def no_peers(_start: int) -> list[wire.ArchiveRecords]:
    """The fetch of a replica that has no peers to ask."""
    return []


def unpacked(fetch: Fetch) -> PeerFetch:
    """The catch-up's fetch: the peers' answers to ``fetch``, their BCs decoded."""
    return lambda start: [[wire.unpack_bc(b) for b in r.bcs] for r in fetch(start)]


@dataclass(frozen=True)
class ArchiveSettings:
    """How the archive service runs."""

    run: str = ""
    """Run id to serve; empty means the run of the first master spec found on the bus."""
    data_dir: str = "runs"
    """Folder that holds ``<run>/archive/archive.bin`` (``<run>/archive-NAME/`` if named)."""
    replica: str = ""
    """This replica's name; empty is the single (or first) replica, in ``<run>/archive/``."""
    query_timeout_s: float = 5.0
    """Timeout of one spec query while discovering the run (retried), and of one fetch."""
    keep_alive: bool = False
    """Stay when the run ends (its master says so); else close the archive and exit 0."""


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
    ) -> None:
        self.run, self.archive = run, archive
        self.form = form
        """What the run's BCs look like (its spec says); a query's BCs must fit it."""
        self.replica = CatchUp(archive, unpacked(fetch), CATCH_UP_WAIT_S)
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

    def on_novelty(self, query: wire.NoveltyQuery) -> wire.NoveltyReply | wire.Error | None:
        """KNN and LID of the query BCs against snapshot ``query.version`` (thread-safe)."""
        reader = self._readers.get()  # one per serving thread: never shared by two queries
        try:
            if self.form is not None:  # before anything is computed
                for packed in query.bcs:
                    self.form.check(packed, "novelty query")
            bcs = [wire.unpack_bc(b) for b in query.bcs]
            self.reach(query.version)
            self._refresh(reader)
            knn, lid = reader.novelty(bcs, query.k, query.version, query.exclude, query.lid_clip)
        except ArchiveFileError as err:
            self.stop_after(err)
            return None
        except (ArchiveError, ValueError, wire.WireError) as err:
            log.warning("rejected novelty query: %s", err)
            return wire.Error(run=self.run, reason=str(err))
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
        """Return once this replica holds ``version`` BCs: wait for adds, then fetch from
        peers; ArchiveError if neither brings it there (never answer from fewer BCs)."""
        if not self.replica.reach(version):
            raise ArchiveError(
                f"archive version {version} does not exist (size {len(self.archive)}, and no"
                " peer replica holds more)"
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
            added, size = self.replica.add(add.index, bc)
        except ArchiveFileError as err:
            self.stop_after(err)
            return None
        except (ArchiveError, ValueError, wire.WireError) as err:
            log.warning("rejected archive add at index %d: %s", add.index, err)
            return wire.Error(run=self.run, reason=str(err))
        if added:
            log.info(
                "recorded BC %d (generation %d, parent %d, %s)",
                add.index,
                add.generation,
                add.parent,
                "x".join(map(str, bc.shape)),
            )
        return wire.ArchiveAck(run=self.run, index=add.index, size=size, duplicate=not added)

    def stop_after(self, err: ArchiveFileError) -> None:
        """A failed write or fsync: answer nothing and stop, so that a restart rereads the file."""
        if self.archive.stopped is None:
            raise err
        self.failed = True
        self.stopping.set()
        log.error("stopping, so that a restart rereads the file: %s", err)

    def on_records(self, fetch: wire.ArchiveFetch) -> wire.ArchiveRecords:
        """The records a peer replica asks for, from ``fetch.start`` on, within FETCH_BYTES."""
        bcs = self.archive.bcs  # only appended to: entries below its length are final
        size = len(bcs)
        end = records_end(
            bcs, fetch.start, min(size, fetch.start + wire.MAX_FETCH_BCS), FETCH_BYTES
        )
        packed = tuple(wire.pack_bc(np.asarray(bc)) for bc in bcs[fetch.start : end])
        return wire.ArchiveRecords(run=self.run, start=fetch.start, size=size, bcs=packed)

    def on_info(self) -> wire.ArchiveInfo:
        """Archive size and where it lives."""
        return wire.ArchiveInfo(
            run=self.run, size=len(self.archive), path=str(self.archive.path or "")
        )


def _discover_run(
    session: zenoh.Session, settings: ArchiveSettings, stopping: threading.Event
) -> str | None:
    """The run to serve: settings.run, or the newest master spec on the bus."""
    if settings.run:
        return settings.run
    finder = ObserverBus(session)  # declares nothing: there is nothing to close
    while not stopping.is_set():
        specs = finder.discover_runs(settings.query_timeout_s, None)
        if specs:
            spec = sorted(specs, key=lambda s: s.created)[-1]
            Config.from_dict(spec.config)
            return spec.run
        log.info("no master on the bus yet; waiting to learn the run id")
        stopping.wait(1.0)
    return None


def _run_form(bus: ArchiveBus, stopping: threading.Event) -> wire.BcForm | None:
    """The BC form the run's spec states, waiting for its master; None if it states none."""
    finder = ObserverBus(bus.session)
    looks = 0
    while not stopping.is_set():
        specs = finder.discover_runs(SPEC_WAIT_S, bus.run)
        if specs:
            if not specs[0].bc_form:
                log.warning("run %s states no BC form: novelty queries are not checked", bus.run)
                return None
            form = wire.BcForm.parse(specs[0].bc_form)
            log.info("run %s: novelty queries must carry BCs of %s", bus.run, form.describe())
            return form
        if looks % SPEC_LOG_EVERY == 0:  # once, then once a minute: an idle wait is quiet
            log.info("archive of run %s: waiting for its master's spec to serve novelty", bus.run)
        looks += 1
    return None


SPEC_WAIT_S = 2.0
"""How long one look for the run's spec waits for its master."""

SPEC_LOG_EVERY = 30
"""Looks for the spec between two "waiting" lines (30 × SPEC_WAIT_S: a minute)."""


def _unusable_data_dir(data_dir: str) -> str | None:
    """Why --data-dir cannot hold archives, or None: checked at start, not only once a
    master has made the run known (which may be hours later)."""
    path = Path(data_dir)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return str(err)
    if not os.access(path, os.W_OK | os.X_OK):
        return f"{path} is not writable"
    return None


def _open_archive(settings: ArchiveSettings, run: str) -> Archive | None:
    """This replica's durable archive of run; None (logged) if its folder is unusable."""
    try:
        return Archive(replica_dir(Path(settings.data_dir) / run, settings.replica))
    except OSError as err:
        log.error("archive of run %s: cannot use --data-dir %s: %s", run, settings.data_dir, err)
        return None


def _watch_end(bus: ArchiveBus, stopping: threading.Event) -> None:
    """Set stopping once the run's master publishes a done status and confirms it."""
    observer = ObserverBus(bus.session)
    observer.follow_status(bus.run)

    def watch() -> None:
        while not stopping.is_set():
            status = observer.next_status(1.0)
            if status is not None and status.phase == Phase.DONE and observer.run_over(bus.run):
                log.info("run %s has ended (its master says so): closing the archive; "
                         "--keep-alive keeps it for a resume", bus.run)  # fmt: skip
                stopping.set()
        observer.close()

    threading.Thread(target=watch, name="nsres-archive-end", daemon=True).start()


def _serve(
    bus: ArchiveBus,
    service: ArchiveService,
    name: str,
    stopping: threading.Event,
    keep_alive: bool = False,
) -> None:
    """Catch up with the peer replicas, then serve novelty too, until stopping is set."""
    bus.serve_records(service.on_records)
    bus.serve_add(service.on_add)  # from now on no add is missed: a gap is fetched
    bus.serve_info(service.on_info)
    try:
        fetched = service.replica.catch_up()
    except ArchiveFileError as err:
        service.stop_after(err)
        return
    bus.declare_alive()  # the master now waits for this replica's acks
    service.form = _run_form(bus, stopping)
    if not keep_alive:
        _watch_end(bus, stopping)
    bus.serve_novelty(service.on_novelty, NOVELTY_THREADS, NOVELTY_BACKLOG)
    log.info("replica %s: %d BCs fetched from peer replicas; serving novelty with %d BCs",
             name, fetched, len(service.archive))  # fmt: skip
    stopping.wait()


def main(conf: zenoh.Config, settings: ArchiveSettings) -> int:
    """Serve one archive replica of one run until SIGINT/SIGTERM."""
    torch.set_num_threads(1)  # queries run side by side, one thread each
    limit_rx(conf, MAX_ARRAYS_PAYLOAD + 2**20)  # a bigger message is dropped on arrival
    shutdown = Shutdown("archive").install()
    stopping = shutdown.event
    if settings.replica:
        wire.check_id(settings.replica, "--replica")
    name = settings.replica or "(unnamed)"
    if (problem := _unusable_data_dir(settings.data_dir)) is not None:
        log.error("archive: cannot use --data-dir %s: %s", settings.data_dir, problem)
        return 1
    with open_session(conf, "archive") as session:
        shutdown.opened()
        run = _discover_run(session, settings, stopping)
        if run is None:
            return 0
        archive = _open_archive(settings, run)
        if archive is None:
            return 1
        log.info("archive of run %s: %d BCs loaded from %s", run, len(archive), archive.path)
        bus = ArchiveBus(session, run)
        fetch = functools.partial(bus.fetch_records, timeout=settings.query_timeout_s)
        service = ArchiveService(run, archive, stopping=stopping, fetch=fetch, name=name)
        try:
            _serve(bus, service, name, stopping, settings.keep_alive)
        finally:
            # The session closes before the queryables are undeclared: with eclipse-zenoh
            # 1.10.2 a queryable that has answered queries, then is undeclared, then loses
            # its session leaves the router routing later queries to it, each waiting for
            # its timeout (a complete one even takes every BEST_MATCHING query); a session
            # that closes with its queryables declared leaves nothing behind (measured).
            session.close()
            bus.close()
            archive.close()
    log.info("archive of run %s closed with %d BCs; replica %s answered %d novelty queries",
             run, len(archive), name, service.answered)  # fmt: skip
    return 1 if service.failed else 0
