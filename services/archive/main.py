"""Archive service: one replica of a Zenoh storage of BCs that answers novelty queries
(eqs. 5 and 6).

It learns the run from the master's spec (or ``--run``), opens its archive.bin
(``<data>/<run>/archive/``, or ``archive-NAME/`` for ``--replica NAME``), reloading every BC
recorded before a restart, and serves four queryables: novelty against a versioned snapshot,
add (acknowledged only after the BC is on disk), info, and records (peer replicas catching up
fetch from it). The maths and the storage are ``common.storage.archive``; the service that
decodes, calls them and encodes is ``services.archive.service``, this module its shell.

Replicas. Several replicas may serve one run; each holds the whole archive. The master sends
every add to all of them and counts it done once every live replica (liveliness token) that
has not refused it has acknowledged it, so each replica writes the same records in the same
order. Every record must extend the master's hash chain (``common.protocols.chain``): each
add states the chain's head before it, and the master answers ``archive/head`` with its
head. At start a replica checks its folder against that head (a folder that holds other
records is refused, naming it, exit code 1), fetches from its peers the records it lacks
(kept only once they reach the master's head), and only then declares its novelty
queryables and its token; an add that skips ahead of it, or a novelty query for a version
it does not hold yet, makes it wait briefly for the master's adds and then fetch from its
peers. A replica never answers from a smaller snapshot than the query's version: it refuses
instead. That protocol is ``common.protocols.catchup``; this service feeds it the decoded
messages.

Sharing. Each replica also serves novelty on its own key (``archive/novelty/<zenoh id>``);
clients spread their queries over the live replicas' own keys (``common.bus``), and the
shared key, which zenoh gives to one replica, is their fallback.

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
import threading
from dataclasses import dataclass
from pathlib import Path

import torch
import zenoh

from common import wire
from common.algorithm.tasks import Phase
from common.bus import (
    MAX_ARRAYS_PAYLOAD,
    ArchiveBus,
    ObserverBus,
    UnreadableRuns,
    find_runs,
    limit_rx,
    open_session,
)
from common.config import Config
from common.storage.archive import Archive, replica_dir
from services.archive.service import (
    HEAD_WAIT_S,
    NOVELTY_BACKLOG,
    NOVELTY_THREADS,
    ArchiveService,
    start,
)
from services.signals import Shutdown

log = logging.getLogger("nsres.archive")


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


def _discover_run(
    session: zenoh.Session, settings: ArchiveSettings, stopping: threading.Event
) -> str | None:
    """The run to serve: settings.run, or the newest master spec on the bus."""
    if settings.run:
        return settings.run
    unreadable = UnreadableRuns("archive")
    while not stopping.is_set():
        offers = find_runs(session, settings.query_timeout_s, None)
        unreadable.note(offers)
        if specs := offers.specs:
            spec = sorted(specs, key=lambda s: s.created)[-1]
            Config.from_dict(spec.config)
            return spec.run
        log.info("no master on the bus yet; waiting to learn the run id")
        stopping.wait(1.0)
    return None


def _spec_form(bus: ArchiveBus, unreadable: UnreadableRuns) -> tuple[bool, wire.BcForm | None]:
    """One look for the run's spec (SPEC_WAIT_S): whether its master answered, and the BC
    form it states (None if it states none); a spec this build cannot read is said once to
    ``unreadable``."""
    offers = find_runs(bus.session, SPEC_WAIT_S, bus.run)
    unreadable.note(offers)
    if not (specs := offers.specs):
        return False, None
    if not specs[0].bc_form:
        log.warning("run %s states no BC form: novelty queries are not checked", bus.run)
        return True, None
    form = wire.BcForm.parse(specs[0].bc_form)
    log.info("run %s: novelty queries must carry BCs of %s", bus.run, form.describe())
    return True, form


def _run_form(
    bus: ArchiveBus, stopping: threading.Event, unreadable: UnreadableRuns
) -> wire.BcForm | None:
    """The BC form the run's spec states, waiting for its master; None if it states none."""
    looks = 0
    while not stopping.is_set():
        found, form = _spec_form(bus, unreadable)
        if found:
            return form
        if looks % SPEC_LOG_EVERY == 0:  # once, then once a minute: an idle wait is quiet
            log.info("archive of run %s: waiting for its master's spec to serve novelty "
                     "(novelty queries are answered busy until then)", bus.run)  # fmt: skip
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
        said_done = False
        while not stopping.is_set():
            status = observer.next_status(1.0)
            said_done |= status is not None and status.phase == Phase.DONE
            # A done status counts once the master confirms it on job/current, or has left
            # after it (a master that exits at once cannot answer the question).
            if said_done and (observer.run_over(bus.run) or not observer.master_alive(bus.run)):
                log.info("run %s has ended (its master says so): closing the archive; "
                         "--keep-alive keeps it for a resume", bus.run)  # fmt: skip
                stopping.set()
        observer.close()

    threading.Thread(target=watch, name="nsres-archive-end", daemon=True).start()


def _learn_form(
    bus: ArchiveBus, service: ArchiveService, stopping: threading.Event, unreadable: UnreadableRuns
) -> None:
    """Learn the run's BC form from its master's spec, on a thread of its own (until then
    novelty queries are answered busy)."""

    def learn() -> None:
        form = _run_form(bus, stopping, unreadable)
        if not stopping.is_set():
            service.set_form(form)

    threading.Thread(target=learn, name="nsres-archive-form", daemon=True).start()


def _serve(
    bus: ArchiveBus,
    service: ArchiveService,
    name: str,
    stopping: threading.Event,
    keep_alive: bool = False,
) -> None:
    """Check the folder against the master's chain and catch up with the peer replicas, then
    serve novelty too, until stopping is set."""
    bus.serve_records(service.on_records)
    bus.serve_add(service.on_add)  # from now on no add is missed: a gap is fetched
    bus.serve_info(service.on_info)
    if not service.form_known.is_set():
        unreadable = UnreadableRuns("archive")
        found, form = _spec_form(bus, unreadable)  # a master that is up says it at once
        if found:
            service.set_form(form)
        else:
            _learn_form(bus, service, stopping, unreadable)
    fetched = start(service, stopping)
    if fetched is None or stopping.is_set():
        return
    if not keep_alive:
        _watch_end(bus, stopping)
    bus.serve_novelty(service.on_novelty, NOVELTY_THREADS, NOVELTY_BACKLOG)
    bus.declare_alive()  # the master now waits for this replica's acks, clients share to it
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
        master = functools.partial(bus.master_head, HEAD_WAIT_S)
        service = ArchiveService(
            run, archive, stopping=stopping, fetch=fetch, name=name, master=master
        )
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
