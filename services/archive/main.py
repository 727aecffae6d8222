"""Archive service: a Zenoh storage of BCs that answers novelty queries (eqs. 5 and 6).

It learns the run from the master's spec (or ``--run``), opens ``<data>/<run>/archive.bin``
(reloading every BC recorded before a restart), and serves three queryables: novelty against
a versioned snapshot, add (acknowledged only after the BC is on disk) and info. The maths and
the storage are ``common.archive``.

Novelty queries are answered on NOVELTY_THREADS threads at once, each with its own
in-memory replica of the archive (the same BC arrays; its own search index), brought up to
date before each query; adds go to the durable archive one at a time. At most
NOVELTY_BACKLOG queries wait for a thread: beyond that a query is answered ``busy``, and a
query whose caller has stopped waiting is dropped unanswered (``common.bus``).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import torch
import zenoh

from common import wire
from common.archive import Archive, ArchiveError, ArchiveFileError
from common.bus import MAX_ARRAYS_PAYLOAD, ArchiveBus, ObserverBus, limit_rx, open_session
from common.config import Config
from services.signals import Shutdown

log = logging.getLogger("nsres.archive")

NOVELTY_THREADS = max(2, min(4, os.cpu_count() or 2))
"""Novelty queries answered at once (the distance work runs in numpy and torch, GIL-free)."""

NOVELTY_BACKLOG = 32
"""Novelty queries that may wait for a thread before more are answered busy."""


@dataclass(frozen=True)
class ArchiveSettings:
    """How the archive service runs."""

    run: str = ""
    """Run id to serve; empty means the run of the first master spec found on the bus."""
    data_dir: str = "runs"
    """Folder that holds ``<run>/archive/archive.bin``."""
    query_timeout_s: float = 5.0
    """Timeout of one spec query while discovering the run (retried)."""


class ArchiveService:
    """Decodes queries, calls ``common.archive.Archive`` and encodes answers."""

    def __init__(
        self,
        run: str,
        archive: Archive,
        readers: int = NOVELTY_THREADS,
        stopping: threading.Event | None = None,
    ) -> None:
        self.run, self.archive = run, archive
        self.stopping = stopping or threading.Event()
        self.failed = False
        """A write or fsync failed: the service stops, unanswered, to be restarted."""
        self._lock = threading.Lock()  # one add at a time
        self._replicas: queue.SimpleQueue[Archive] = queue.SimpleQueue()
        for _ in range(max(1, readers)):
            self._replicas.put(Archive())

    def on_novelty(self, query: wire.NoveltyQuery) -> wire.NoveltyReply | wire.Error:
        """KNN and LID of the query BCs against snapshot ``query.version`` (thread-safe)."""
        replica = self._replicas.get()  # one per serving thread: never shared by two queries
        try:
            bcs = [wire.unpack_bc(b) for b in query.bcs]
            self._catch_up(replica)
            knn, lid = replica.novelty(bcs, query.k, query.version, query.exclude)
        except (ArchiveError, ValueError, wire.WireError) as err:
            log.warning("rejected novelty query: %s", err)
            return wire.Error(run=self.run, reason=str(err))
        finally:
            self._replicas.put(replica)
        return wire.NoveltyReply(run=self.run, version=query.version, knn=knn, lid=lid)

    def _catch_up(self, replica: Archive) -> None:
        """Give a replica the BCs the durable archive has acknowledged since its last query."""
        bcs = self.archive.bcs  # only appended to: entries below its length are final
        for index in range(len(replica), len(bcs)):
            replica.add(index, bcs[index])

    def on_add(self, add: wire.ArchiveAdd) -> wire.ArchiveAck | wire.Error | None:
        """Record a promoted BC durably, then acknowledge it.

        A failed write or fsync is not answered at all: the service stops (exit 1), the
        master keeps asking, and a restarted archive rereads the file and takes the add.
        """
        try:
            bc = wire.unpack_bc(add.bc)
            with self._lock:
                added = self.archive.add(add.index, bc)
                size = len(self.archive)
        except ArchiveFileError as err:
            if self.archive.stopped is None:
                raise
            self.failed = True
            self.stopping.set()
            log.error("stopping, so that a restart rereads the file: %s", err)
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

    def on_info(self) -> wire.ArchiveInfo:
        """Archive size and where it lives."""
        return wire.ArchiveInfo(
            run=self.run, size=len(self.archive), k=0, path=str(self.archive.path or "")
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


def main(conf: zenoh.Config, settings: ArchiveSettings) -> int:
    """Serve the archive of one run until SIGINT/SIGTERM."""
    torch.set_num_threads(1)  # queries run side by side, one thread each
    limit_rx(conf, MAX_ARRAYS_PAYLOAD + 2**20)  # a bigger message is dropped on arrival
    shutdown = Shutdown("archive").install()
    stopping = shutdown.event
    with open_session(conf, "archive") as session:
        shutdown.opened()
        run = _discover_run(session, settings, stopping)
        if run is None:
            return 0
        try:
            archive = Archive(Path(settings.data_dir) / run / "archive")
        except OSError as err:
            log.error(
                "archive of run %s: cannot use --data-dir %s: %s", run, settings.data_dir, err
            )
            return 1
        log.info("archive of run %s: %d BCs loaded from %s", run, len(archive), archive.path)
        service = ArchiveService(run, archive, stopping=stopping)
        bus = ArchiveBus(session, run)
        try:
            bus.serve_novelty(service.on_novelty, NOVELTY_THREADS, NOVELTY_BACKLOG)
            bus.serve_add(service.on_add)
            bus.serve_info(service.on_info)
            bus.declare_alive()
            stopping.wait()
        finally:
            bus.close()
            archive.close()
    log.info("archive of run %s closed with %d BCs", run, len(archive))
    return 1 if service.failed else 0
