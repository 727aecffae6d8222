"""The role clients: what each nsres process says on the bus, in domain verbs.

A service holds one role client for its run (:class:`MasterBus`, :class:`WorkerBus`,
:class:`ArchiveBus`) and calls verbs on it, such as ``publish_job``, ``claim`` or
``query_novelty``.  A tool that only looks (``nsres status``, ``health``, ``spy``, the
archive learning its run) holds an :class:`ObserverBus`, which serves nothing and is not
tied to one run.  All key expressions and messages come from :mod:`common.wire`; the
threads, decoding and serving the run's clients share are :mod:`common.bus.base`.
:func:`find_runs` returns the specs the masters serve (possibly none) and the runs whose
spec this build cannot read.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable, Iterable
from typing import Final, NamedTuple, Self

import zenoh

from common import wire
from common.bus.base import BACKLOG, _Bus, _get, _matched, _Undeclarable, _wait_matched
from common.bus.session import _LIVE, BusError

log = logging.getLogger("nsres.bus")

QUERY_TIMEOUT: Final = 5.0
"""Default seconds to wait for spec, job, claim and info replies."""

ARCHIVE_TIMEOUT: Final = 30.0
"""Default seconds to wait for novelty and archive-add replies (they may hit the disk)."""

MAX_ARRAYS_PAYLOAD: Final = wire.MAX_INFLATE + wire.MAX_INFLATE // 1000 + 2**16
"""Largest valid NoveltyQuery or ArchiveAdd: packed BCs of MAX_INFLATE bytes, and a header."""

NOVELTY_DEADLINE: Final = 30.0
"""Longest a novelty query waits for the archive, whatever timeout it states (workers and
the master ask with 10 s and 5 s, and retry)."""


def _busy_last(error: wire.Error) -> bool:
    """Sort key that puts a refusal before a busy answer."""
    return error.reason.startswith(wire.BUSY)


class Offers(NamedTuple):
    """What the masters answered to a spec query: the specs this build reads, and the runs
    whose answer it cannot read, each with why (another nsres version, a damaged answer)."""

    specs: list[wire.Spec]
    unreadable: dict[str, str]


def find_runs(
    session: zenoh.Session, timeout: float = QUERY_TIMEOUT, run: str | None = None
) -> Offers:
    """The runs served on the network now (only ``run`` if given), read or not.

    For one run, waits up to ``timeout`` for its master; for all runs it takes whatever
    answers (zenoh 1.10 does not report remote matches for a wildcard querier).
    """
    key = wire.all_specs_key() if run is None else wire.spec_key(run)
    start = time.monotonic()
    if run is not None:
        querier = session.declare_querier(key)
        try:
            if not _wait_matched(querier, timeout):
                return Offers([], {})
        finally:
            querier.undeclare()
    offers = Offers([], {})
    for reply in _get(session, key, None, timeout - (time.monotonic() - start)):
        if reply.ok is not None:
            _read_offer(reply.ok, offers)
    for spec in offers.specs:  # a run some master serves readably is not unreadable
        offers.unreadable.pop(spec.run, None)
    return offers


def _read_offer(sample: zenoh.Sample, offers: Offers) -> None:
    """Add one spec answer to offers: its Spec, or its run with why it is unreadable (an
    answer on no run's key names no run: it is dropped)."""
    try:
        offers.specs.append(wire.Spec.from_bytes(sample.payload.to_bytes()))
    except wire.WireError as exc:
        try:
            run = wire.parse_key(sample.key_expr).run
        except wire.WireError:
            log.debug("discover: dropped an answer on %s: %s", sample.key_expr, exc)
            return
        advice = "; a run's services and the tools that attach to it must run one nsres version"
        offers.unreadable[run] = f"{exc}{advice if isinstance(exc, wire.VersionError) else ''}"


class UnreadableRuns:
    """Says once for each run and reason why a run's spec cannot be read here, so that a
    process that looks for runs every second does not repeat it every second. It remembers
    at most LIMIT of them (a forged answer can name any run)."""

    LIMIT: Final = 256

    def __init__(self, who: str) -> None:
        self.who = who
        self._said: set[tuple[str, str]] = set()

    def note(self, offers: Offers) -> None:
        """Warn of each unreadable run of offers not warned of before."""
        for run, why in offers.unreadable.items():
            if (run, why) in self._said or len(self._said) >= self.LIMIT:
                continue
            self._said.add((run, why))
            log.warning("%s: cannot serve run %s: its master's spec is unreadable: %s",
                        self.who, run, why)  # fmt: skip


def says_done(reply: wire.Job | wire.Error | None) -> bool | None:
    """What a job/current answer says of the run: over (True), served (False), or nothing."""
    if isinstance(reply, wire.Error):
        return reply.reason.startswith(wire.RUN_OVER)
    return False if isinstance(reply, wire.Job) else None


class _NoveltyClient(_Bus):
    """Novelty queries shared out over the run's live archive replicas.

    Each query goes to one replica's own key (``archive/novelty/<id>``), the live replicas
    taken in turn from a starting point of this client's own (so that many clients spread
    evenly); the replicas are those holding a liveliness token whose own queryable this
    client's querier sees. Should that replica not answer with novelties (gone, refusing,
    busy, or a reply with another number of entries than BCs), the query goes to the shared
    key, which zenoh gives to one replica.
    """

    def __init__(self, session: zenoh.Session, run: str, ident: str | None = None) -> None:
        super().__init__(session, run, ident)
        self._replicas: set[str] | None = None
        """The run's live archive replicas (watched from the first query on)."""
        self._turns = itertools.count(zlib.crc32(self.ident.encode()))

    def query_novelty(
        self,
        query: wire.NoveltyQuery,
        timeout: float = ARCHIVE_TIMEOUT,
        cancel: zenoh.CancellationToken | None = None,
    ) -> wire.NoveltyReply | wire.Error | None:
        """Ask the archive for the novelty of ``query.bcs`` (one entry per BC); cancelling
        ``cancel`` ends the wait with None. A reply with another number of entries is bad
        input (rejected, as no answer from that replica): the next key is asked."""
        deadline, reply = time.monotonic() + timeout, None
        for key in self._novelty_keys():
            left = deadline - time.monotonic()
            if left <= 0 or (cancel is not None and cancel.is_cancelled):
                break
            answer = self._request("novelty", key, query, wire.NoveltyReply, left, cancel)
            if isinstance(answer, wire.NoveltyReply) and answer.knn.size != len(query.bcs):
                self._reject("novelty", key, f"{answer.knn.size} novelties for"
                             f" {len(query.bcs)} BCs")  # fmt: skip
                answer = None
            reply = answer if answer is not None or reply is None else reply
            if isinstance(answer, wire.NoveltyReply):
                break
        return reply

    def novelty_replicas(self) -> list[str]:
        """The replicas a query may be shared out to now: live, their own key matched."""
        with self._lock:
            watch = self._replicas is None
            if self._replicas is None:
                self._replicas = set()
            live = sorted(self._replicas)
        if watch:
            self._watch_alive("archive", self._replica_joins, self._replica_leaves)
        keys = {r: wire.replica_novelty_key(self.run, r) for r in live}
        return [r for r in live if _matched(self._querier(keys[r]))]

    def _novelty_keys(self) -> list[str]:
        """The keys one query tries in order: a live replica's own, then the shared one."""
        shared = wire.novelty_key(self.run)
        replicas = self.novelty_replicas()
        if not replicas:
            return [shared]
        return [wire.replica_novelty_key(self.run, replicas[next(self._turns) % len(replicas)]),
                shared]  # fmt: skip

    def _replica_joins(self, replica: str) -> None:
        with self._lock:
            if self._replicas is not None:
                self._replicas.add(replica)

    def _replica_leaves(self, replica: str) -> None:
        with self._lock:
            if self._replicas is not None:
                self._replicas.discard(replica)


class MasterBus(_NoveltyClient):
    """The master's side: spec and jobs out, claims and results in, archive queries."""

    role = "master"

    def __init__(self, session: zenoh.Session, run: str, ident: str | None = None) -> None:
        super().__init__(session, run, ident)
        self.refusing_replicas: dict[str, str] = {}
        """Archive replicas whose last answer to an add was a refusal (not busy), and why:
        adds do not wait for them."""

    def serve_spec(self, spec: Callable[[], wire.Spec]) -> None:
        """Answer queries on ``nsres/R/spec`` (and ``nsres/*/spec``) with ``spec()``."""
        self._serve("spec", wire.spec_key(self.run), None, spec)

    def put_spec(self, spec: wire.Spec) -> None:
        """Put the Spec once on ``nsres/R/spec``, for subscribers such as spies."""
        self.session.put(
            wire.spec_key(self.run),
            self._own(spec),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def publish_job(self, job: wire.Job) -> None:
        """Publish a Job to every worker (reliable; blocks rather than drops)."""
        self._publisher(wire.job_key(self.run)).put(self._own(job))

    def serve_current_job(self, current: Callable[[], wire.Job | wire.Error | None]) -> None:
        """Answer ``nsres/R/job/current`` with ``current()``; None sends no reply."""
        self._serve("current-job", wire.current_job_key(self.run), None, current)

    def serve_claims(self, handler: Callable[[wire.Claim], wire.Grant | wire.Error]) -> None:
        """Answer each Claim with ``handler(claim)``; one on ``claim/<w>`` must name ``w``."""

        def check(key: str, claim: wire.Claim) -> str | None:
            owner = wire.parse_key(key).rest
            if owner and owner != claim.worker:
                return f"claim for worker {claim.worker!r} on the key of {owner!r}"
            return None

        self._serve("claim", wire.claims_key(self.run), wire.Claim, handler, check_key=check)

    def on_result(
        self,
        handler: Callable[[wire.Result], None],
        max_bytes: int = wire.MAX_PAYLOAD,
        on_mismatch: Callable[[wire.Result, str], None] | None = None,
    ) -> None:
        """Call ``handler(result)`` for each valid Result whose worker matches its key.

        A payload above ``max_bytes`` is refused before it is decoded.  A Result for another
        worker than its key names is rejected and also given to ``on_mismatch(result, key)``.
        """

        def check(result: wire.Result, key: str) -> None:
            if result.worker != wire.parse_key(key).rest:
                self._reject("result", key, f"worker {result.worker!r} does not match the key")
                if on_mismatch is not None:
                    on_mismatch(result, key)
            else:
                handler(result)

        self._subscribe("result", wire.results_key(self.run), wire.Result, check, max_bytes)

    def watch_workers(
        self,
        on_join: Callable[[str], None] | None = None,
        on_leave: Callable[[str], None] | None = None,
    ) -> None:
        """Follow worker liveliness; workers already alive are reported as joins."""

        def ignore(_worker: str) -> None:
            pass

        self._watch_alive("worker", on_join or ignore, on_leave or ignore)

    def wait_job_listeners(self, timeout: float) -> bool:
        """Wait until some subscriber (a worker) matches the job key; False on timeout."""
        return _wait_matched(self._publisher(wire.job_key(self.run)), timeout)

    def wait_for_archive(self, timeout: float) -> bool:
        """Wait until the archive's novelty queryable is reachable; False on timeout."""
        return _wait_matched(self._querier(wire.novelty_key(self.run)), timeout)

    def add_to_archive(
        self, add: wire.ArchiveAdd, timeout: float = ARCHIVE_TIMEOUT
    ) -> wire.ArchiveAck | wire.Error | None:
        """Store a BC at ``add.index`` on every archive replica; an ack once each live one
        (holding a liveliness token) has written it, else a refusal, or None (ask again).

        A replica that refuses an add (not busy) is dropped from the replicas waited for,
        and taken back once it acknowledges one: the run goes on while one replica writes.
        """
        key, start = wire.archive_add_key(self.run), time.monotonic()
        if not _wait_matched(self._querier(key), timeout):
            return None
        live = self.archive_replicas(timeout - (time.monotonic() - start))

        def everyone(replies: list[tuple[str, wire.ArchiveAck | wire.Error]]) -> bool:
            return bool(live) and live <= {zid for zid, _ in replies}

        left = timeout - (time.monotonic() - start)
        replies = self._ask_every("archive-add", key, add, wire.ArchiveAck, left, enough=everyone)
        acks = {zid: r for zid, r in replies if isinstance(r, wire.ArchiveAck)}
        self._judge_replicas(add.index, acks.keys(), replies)
        missing = live - acks.keys() - self.refusing_replicas.keys()
        if acks and not missing:
            return acks[min(acks)]
        errors = sorted((r for _, r in replies if isinstance(r, wire.Error)), key=_busy_last)
        if missing:
            log.info("%s: add %d not acknowledged yet by archive replica(s) %s",
                     self.run, add.index, ", ".join(sorted(missing)))  # fmt: skip
        return errors[0] if errors else None

    def _judge_replicas(
        self,
        index: int,
        acked: Iterable[str],
        replies: list[tuple[str, wire.ArchiveAck | wire.Error]],
    ) -> None:
        """Drop the replicas that refused the add from those waited for; take back those
        that acknowledged it."""
        refusing = self.refusing_replicas
        for zid in acked:
            if refusing.pop(zid, None) is not None:
                log.info("%s: archive replica %s acknowledges adds again", self.run, zid)
        for zid, reply in replies:
            if isinstance(reply, wire.Error) and not _busy_last(reply) and zid not in refusing:
                refusing[zid] = reply.reason
                log.warning("%s: archive replica %s refused add %d (%s); the master no longer"
                            " waits for it", self.run, zid, index, reply.reason)  # fmt: skip

    def archive_replicas(self, timeout: float = QUERY_TIMEOUT) -> set[str]:
        """Ids of the archive replicas alive now (their liveliness tokens); a token on no
        valid key (a forged id) is skipped, counted and logged now and then."""
        return self._alive_ids("archive", timeout)

    def other_masters(self, timeout: float = QUERY_TIMEOUT) -> set[str]:
        """Ids of the run's masters alive now other than this one (their liveliness tokens)."""
        return self._alive_ids("master", timeout) - {self.ident}

    def _alive_ids(self, role: str, timeout: float) -> set[str]:
        """Ids of the run's processes of role alive now; a token on no valid key is skipped,
        counted and logged now and then."""
        found = set()
        key = wire.alive_role_key(self.run, role)
        for reply in self.session.liveliness().get(key, timeout=max(timeout, 0.001)):
            if reply.ok is None:
                continue
            try:
                found.add(wire.parse_key(reply.ok.key_expr).rest.split("/")[1])
            except wire.WireError as exc:
                self.rejected[f"alive-{role}"] += 1
                self._now_and_then(f"alive-{role}", "%s: skipped a token of the %s role: %s",
                                   self.run, role, exc)  # fmt: skip
        return found

    def serve_archive_head(self, head: Callable[[], wire.ArchiveHead | None]) -> None:
        """Answer ``nsres/R/archive/head`` with ``head()``: the archive chain's head as this
        master has built it (None sends no reply: not known yet)."""
        self._serve("archive-head", wire.archive_head_key(self.run), None, head)

    def archive_info(self, timeout: float = QUERY_TIMEOUT) -> wire.ArchiveInfo | wire.Error | None:
        """Ask the archive for its size, k and path."""
        return self._request(
            "archive-info", wire.archive_info_key(self.run), None, wire.ArchiveInfo, timeout
        )

    def publish_status(self, status: wire.Status) -> None:
        """Publish progress (best effort: dropped rather than stalling the master); the run's
        done status blocks rather than drops, as jobs do: it is the run's last word, which a
        worker without --follow leaves on."""
        if status.phase == wire.Phase.DONE:
            self.session.put(wire.status_key(self.run), self._own(status),
                             congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        else:
            self._publisher(wire.status_key(self.run), block=False).put(self._own(status))


class WorkerBus(_NoveltyClient):
    """A worker's side: spec and jobs in, claims, results out."""

    role = "worker"

    def __init__(self, session: zenoh.Session, run: str, worker_id: str) -> None:
        super().__init__(session, run, worker_id)

    @property
    def worker_id(self) -> str:
        """This worker's id."""
        return self.ident

    def fetch_spec(self, timeout: float = QUERY_TIMEOUT) -> wire.Spec | wire.Error | None:
        """Ask the master for this run's Spec."""
        return self._request("spec", wire.spec_key(self.run), None, wire.Spec, timeout)

    def current_job(
        self, timeout: float = QUERY_TIMEOUT, cancel: zenoh.CancellationToken | None = None
    ) -> wire.Job | wire.Error | None:
        """The master's answer on job/current: its Job, an Error (once the run is over), or
        None (no job yet, no answer, or ``cancel`` was cancelled while it waited)."""
        key = wire.current_job_key(self.run)
        return self._request("current-job", key, None, wire.Job, timeout, cancel)

    def fetch_current_job(self, timeout: float = QUERY_TIMEOUT) -> wire.Job | None:
        """Ask the master for its current Job; None if it has none or did not answer."""
        reply = self.current_job(timeout)
        return reply if isinstance(reply, wire.Job) else None

    def on_job(self, handler: Callable[[wire.Job], None]) -> None:
        """Call ``handler(job)`` for every valid Job the master publishes."""
        self._subscribe("job", wire.job_key(self.run), wire.Job, lambda job, _key: handler(job))

    def on_status(self, handler: Callable[[wire.Status], None]) -> None:
        """Call ``handler(status)`` for every valid Status the master publishes."""
        self._subscribe(
            "status", wire.status_key(self.run), wire.Status, lambda status, _key: handler(status)
        )

    def claim(
        self,
        job_id: int,
        max_tasks: int,
        timeout: float = QUERY_TIMEOUT,
        cancel: zenoh.CancellationToken | None = None,
    ) -> wire.Grant | wire.Error | None:
        """Ask the master for up to ``max_tasks`` tasks of ``job_id`` (on ``claim/<id>``);
        cancelling ``cancel`` ends the wait with None."""
        request = wire.Claim(run=self.run, worker=self.ident, job_id=job_id, max_tasks=max_tasks)
        key = wire.claim_key(self.run, self.ident)
        return self._request("claim", key, request, wire.Grant, timeout, cancel)

    def master_says_done(
        self, timeout: float = QUERY_TIMEOUT, cancel: zenoh.CancellationToken | None = None
    ) -> bool | None:
        """Whether the run is over: True if no master serves it or the master says it ended,
        False if the master serves a job, None if it did not say (no job yet, no answer, or
        ``cancel`` was cancelled while it waited)."""
        if not self.master_reachable(min(1.0, timeout)):  # a fresh querier learns within 1 s
            return True
        return says_done(self.current_job(timeout, cancel))

    def master_reachable(self, timeout: float) -> bool:
        """Whether the master's current-job queryable matches (waiting up to ``timeout``)."""
        return _wait_matched(self._querier(wire.current_job_key(self.run)), timeout)

    def watch_master(self, on_join: Callable[[str], None], on_leave: Callable[[str], None]) -> None:
        """Follow the liveliness of this run's master; one alive now is reported as a join.

        A leave comes when the master's session ends or this worker loses its router.
        """
        self._watch_alive("master", on_join, on_leave)

    def publish_result(self, result: wire.Result) -> None:
        """Publish one finished episode (reliable; blocks rather than drops)."""
        if result.worker != self.ident:
            raise BusError(f"Result.worker {result.worker!r} is not this worker {self.ident!r}")
        self._publisher(wire.result_key(self.run, self.ident)).put(self._own(result))

    def wait_for_master(self, timeout: float) -> bool:
        """Wait until the master's claim queryable is reachable; False on timeout."""
        return _wait_matched(self._querier(wire.claim_key(self.run, self.ident)), timeout)

    def wait_result_listener(self, timeout: float) -> bool:
        """Wait until some subscriber (the master) matches this worker's result key."""
        return _wait_matched(self._publisher(wire.result_key(self.run, self.ident)), timeout)


class ArchiveBus(_Bus):
    """One archive replica's side: novelty, add, info and records queryables, and fetches.

    Every replica of a run serves the same keys, and novelty on a key of its own too.  The
    shared novelty queryable is declared complete, so a novelty query (BEST_MATCHING) on
    it reaches one replica, the one zenoh picks; clients share their queries out over the
    replicas' own keys (:class:`_NoveltyClient`); adds reach all of them (the master asks
    with target ALL); a replica catching up fetches records from all the others.
    """

    role = "archive"

    def serve_novelty(
        self,
        handler: Callable[[wire.NoveltyQuery], wire.NoveltyReply | wire.Error | None],
        workers: int = 1,
        backlog: int = BACKLOG,
        max_deadline: float = NOVELTY_DEADLINE,
    ) -> None:
        """Answer each NoveltyQuery with ``handler(query)``, on ``workers`` threads at once,
        on the shared key and on this replica's own; none is kept waiting longer than
        ``max_deadline``."""
        self._serve(
            "novelty", wire.novelty_key(self.run), wire.NoveltyQuery, handler,
            workers=workers, backlog=backlog, max_bytes=MAX_ARRAYS_PAYLOAD, complete=True,
            max_deadline=max_deadline, also=wire.replica_novelty_key(self.run, self.ident),
        )  # fmt: skip

    def serve_records(self, handler: Callable[[wire.ArchiveFetch], wire.ArchiveRecords]) -> None:
        """Answer each ArchiveFetch of a peer replica with ``handler(fetch)``."""
        self._serve("archive-records", wire.archive_records_key(self.run), wire.ArchiveFetch,
                    handler)  # fmt: skip

    def fetch_records(
        self, start: int, stop: int | None = None, timeout: float = QUERY_TIMEOUT
    ) -> list[tuple[str, wire.ArchiveRecords]]:
        """What every other replica holds from index ``start`` on (before ``stop``): one
        (replica, answer) pair per replica that answered, maybe none."""
        fetch = wire.ArchiveFetch(run=self.run, start=start, stop=stop)
        key = wire.archive_records_key(self.run)
        replies = self._ask_every(
            "archive-records", key, fetch, wire.ArchiveRecords, timeout, remote_only=True
        )
        return [
            (zid, r)
            for zid, r in replies
            if isinstance(r, wire.ArchiveRecords) and r.start == start
        ]

    def master_head(self, timeout: float = QUERY_TIMEOUT) -> wire.ArchiveHead | None:
        """The archive chain's head as the run's master states it; None if it did not."""
        reply = self._request(
            "archive-head", wire.archive_head_key(self.run), None, wire.ArchiveHead, timeout
        )
        return reply if isinstance(reply, wire.ArchiveHead) else None

    def serve_add(
        self, handler: Callable[[wire.ArchiveAdd], wire.ArchiveAck | wire.Error | None]
    ) -> None:
        """Answer each ArchiveAdd with ``handler(add)``, which must write durably first (None:
        no answer at all)."""
        self._serve(
            "archive-add", wire.archive_add_key(self.run), wire.ArchiveAdd, handler,
            max_bytes=MAX_ARRAYS_PAYLOAD,
        )  # fmt: skip

    def serve_info(self, handler: Callable[[], wire.ArchiveInfo]) -> None:
        """Answer info queries with ``handler()``."""
        self._serve("archive-info", wire.archive_info_key(self.run), None, handler)


class Alive(NamedTuple):
    """One liveliness token: a process of ``role`` with id ``ident`` on ``run``."""

    run: str
    role: str
    ident: str


class ObserverBus:
    """A watcher's side: asks who is alive, what runs and archives there are, and listens.

    It declares no liveliness token and serves nothing.  Callbacks given to :meth:`watch`
    run on zenoh's threads, so they should only queue what they get.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._entities: list[_Undeclarable] = []
        self._lock = threading.Lock()
        self._statuses: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._status_run: str | None = None
        _LIVE.add(self)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare every subscription (the session stays open)."""
        _LIVE.discard(self)
        with self._lock:
            entities, self._entities = self._entities, []
        for entity in reversed(entities):
            with contextlib.suppress(zenoh.ZError):  # already gone with its session
                entity.undeclare()

    def _keep(self, entity: _Undeclarable) -> None:
        with self._lock:
            self._entities.append(entity)

    def routers(self) -> list[str]:
        """Zenoh ids of the routers the session is connected to now."""
        return [str(zid) for zid in self.session.info.routers_zid()]

    def alive(self, run: str | None = None, timeout: float = QUERY_TIMEOUT) -> list[Alive]:
        """Every liveliness token of ``run`` (of every run if None) that answers in time."""
        out = []
        for reply in self.session.liveliness().get(wire.alive_keys(run), timeout=timeout):
            if reply.ok is None:
                continue
            try:
                parts = wire.parse_key(reply.ok.key_expr)
            except wire.WireError:
                continue
            role, ident = parts.rest.split("/", 1)
            out.append(Alive(parts.run, role, ident))
        return out

    def archive_replica_infos(
        self, run: str, timeout: float = QUERY_TIMEOUT
    ) -> dict[str, wire.ArchiveInfo]:
        """Every archive replica of ``run`` that answers: its ArchiveInfo, by zenoh id."""
        out = {}
        target = zenoh.QueryTarget.ALL
        for reply in _get(self.session, wire.archive_info_key(run), None, timeout, target):
            if reply.ok is None or reply.replier_id is None:
                continue
            with contextlib.suppress(wire.WireError):
                info = wire.ArchiveInfo.from_bytes(reply.ok.payload.to_bytes())
                if info.run == run:
                    out[str(reply.replier_id.zid)] = info
        return out

    def archive_info(self, run: str, timeout: float = QUERY_TIMEOUT) -> wire.ArchiveInfo | None:
        """The archive of ``run``: its size, k and path; None if no archive answered."""
        for reply in _get(self.session, wire.archive_info_key(run), None, timeout):
            if reply.ok is None:
                continue
            try:
                info = wire.ArchiveInfo.from_bytes(reply.ok.payload.to_bytes())
            except wire.WireError:
                continue
            if info.run == run:
                return info
        return None

    def follow_status(self, run: str) -> None:
        """Keep every Status the master of ``run`` publishes from now on (see next_status)."""
        self._status_run = wire.check_run(run)
        subscriber = self.session.declare_subscriber(
            wire.status_key(run), lambda sample: self._statuses.put(sample.payload.to_bytes())
        )
        self._keep(subscriber)

    def run_over(self, run: str, timeout: float = QUERY_TIMEOUT) -> bool:
        """Whether the master of run says, on job/current, that the run has ended (a master
        that does not answer says nothing: the run may be resumed)."""
        for reply in _get(self.session, wire.current_job_key(run), None, timeout):
            if reply.err is not None:
                with contextlib.suppress(wire.WireError):
                    error = wire.Error.from_bytes(reply.err.payload.to_bytes())
                    if error.run == run and says_done(error):
                        return True
        return False

    def master_alive(self, run: str, timeout: float = QUERY_TIMEOUT) -> bool:
        """Whether a master of run holds its liveliness token now."""
        key = wire.alive_role_key(run, "master")
        replies = self.session.liveliness().get(key, timeout=max(timeout, 0.001))
        return any(reply.ok is not None for reply in replies)

    def next_status(self, timeout: float) -> wire.Status | None:
        """The next valid Status of the followed run within ``timeout`` seconds, or None.

        One that came in already is taken even when no time is left (``timeout`` <= 0).
        """
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                payload = (
                    self._statuses.get(timeout=left) if left > 0 else self._statuses.get_nowait()
                )
            except queue.Empty:
                break
            try:
                status = wire.Status.from_bytes(payload)
            except wire.WireError:
                continue
            if status.run == self._status_run:
                return status
        return None

    def watch(
        self,
        keyexpr: str,
        on_data: Callable[[str, bytes], None],
        on_liveliness: Callable[[str, bool], None] | None = None,
    ) -> None:
        """Call ``on_data(key, payload)`` for every publication on ``keyexpr``, valid or not,
        and ``on_liveliness(key, alive)`` as tokens appear and go (those alive now first)."""
        try:
            self._keep(
                self.session.declare_subscriber(
                    keyexpr, lambda s: on_data(str(s.key_expr), s.payload.to_bytes())
                )
            )
            if on_liveliness is not None:
                self._keep(
                    self.session.liveliness().declare_subscriber(
                        keyexpr,
                        lambda s: on_liveliness(str(s.key_expr), s.kind == zenoh.SampleKind.PUT),
                        history=True,
                    )
                )
        except zenoh.ZError as exc:
            raise BusError(f"cannot subscribe to {keyexpr!r}: {exc}") from None
