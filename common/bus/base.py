"""What every role client shares: subscriptions, queries and serving queries.

Threads.  Every subscription and queryable is a zenoh FIFO channel drained by one daemon
thread of ours, so handlers may block without stalling zenoh's network threads; calls to
one handler are sequential.  Handlers therefore run on bus threads, not zenoh's.

Bad input.  A payload that fails to decode is never passed to a handler: it is logged once
(logger ``nsres.bus``), counted in ``bus.rejected[kind]`` and, for a query, answered with a
:class:`wire.Error`.  Handler exceptions are logged with a traceback, counted in
``bus.handler_errors[kind]`` and, for a query, answered with an Error.

Queries.  Every query has an explicit timeout and uses consolidation NONE.  Its target is
zenoh's default, BEST_MATCHING: one *complete* queryable if any matches (zenoh's nearest,
on one router the first in its table), else every match; :meth:`_Bus._ask_every` asks
every match (target ALL) and says who answered.  A query verb
first waits (within its timeout) for a matching queryable to be reachable, then asks.  It
returns the reply message (a valid answer before any Error, should several answer); the
other side's :class:`wire.Error` if it refused; or None if nothing answered within the
timeout.  It never raises for a missing peer, so callers retry in their own loop.  A verb
that takes a ``cancel`` token (zenoh's CancellationToken) returns None as soon as another
thread cancels it: a worker stops waiting on a master that has left.

Serving.  A query carries its timeout and its sender's id as its attachment (ASCII
``seconds;id``).  One thread per queryable takes queries off zenoh's channel, refuses at
once those too large for the kind and, when its bounded backlog is full or the sender
already has :data:`PER_SENDER` queries waiting, answers ``Error("busy: ...")``; ``workers``
threads answer the rest earliest deadline first, dropping unanswered (and counting in
``bus.expired``) each query whose caller has stopped waiting.  A query without a timeout is
worth :data:`DEFAULT_DEADLINE` seconds, and none more than the queryable's ``max_deadline``.
So queries that state long deadlines and are then abandoned wait behind every shorter one
and expire, and one sender cannot hold up another's query by more than its own few.

Measured with eclipse-zenoh 1.10.2: under CongestionControl.DROP fragments wait at most
50 ms before being dropped, so jobs and results use BLOCK; a link blocked 5 s closes.  A
querier's matching status sees remote queryables on a concrete key, not on a wildcard.
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import itertools
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from typing import Any, ClassVar, Final, NamedTuple, Protocol, Self, TypeVar

import zenoh

from common import wire
from common.bus.session import _LIVE, BusError

log = logging.getLogger("nsres.bus")

CHANNEL_CAPACITY: Final = 1024
"""Samples or queries buffered per subscription before zenoh applies back-pressure."""

DEFAULT_DEADLINE: Final = 10.0
"""Seconds a query that states no timeout is worth answering (zenoh's default timeout)."""

MAX_DEADLINE: Final = 300.0
"""Longest a query is kept waiting for an answer, whatever timeout it states."""

BACKLOG: Final = 1024
"""Queries one queryable holds waiting for a thread before it answers busy."""

BACKLOG_BYTES: Final = 256 * 2**20
"""Payload bytes one queryable holds waiting for a thread before it answers busy."""

PER_SENDER: Final = 32
"""Queries of one sender (by its stated id; all anonymous ones together) one queryable holds
waiting before it answers that sender busy."""

CANCEL_POLL_S: Final = 0.05
"""How often a wait for a matching queryable looks at its token and its querier (which a
close in another thread undeclares)."""

LOG_EVERY: Final = 10.0
"""Seconds between two log lines about the same recurring event (busy, expired queries)."""

M = TypeVar("M", bound=wire.Message)


class _Undeclarable(Protocol):
    def undeclare(self) -> None: ...


class _Matchable(Protocol):
    @property
    def matching_status(self) -> Any: ...

    def declare_matching_listener(self, handler: Any) -> Any: ...


def _matched(entity: _Matchable) -> bool:
    """Whether a publisher/querier has a match now (no wait)."""
    return bool(entity.matching_status.matching)


def _wait_matched(
    entity: _Matchable, timeout: float, cancel: zenoh.CancellationToken | None = None
) -> bool:
    """Wait until a publisher/querier has a match (subscriber/queryable); False on timeout,
    as soon as ``cancel`` is cancelled, or once the entity is undeclared (its client closed
    in another thread)."""
    try:
        return _matched_within(entity, timeout, cancel)
    except zenoh.ZError:  # "Undeclared querier": closed while it waited, so no match
        return False


def _matched_within(
    entity: _Matchable, timeout: float, cancel: zenoh.CancellationToken | None
) -> bool:
    """``_wait_matched``, raising ZError if the entity is undeclared meanwhile."""
    if entity.matching_status.matching:
        return True
    matched = threading.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            matched.set()

    listener = entity.declare_matching_listener(on_status)
    deadline = time.monotonic() + max(timeout, 0.0)
    try:  # re-check: a match may have come between the first check and the declaration
        while not entity.matching_status.matching:
            left = deadline - time.monotonic()
            if left <= 0 or (cancel is not None and cancel.is_cancelled):
                return False
            if matched.wait(min(left, CANCEL_POLL_S)):  # polled: a cancel, or the entity
                return True  # undeclared, ends the wait within CANCEL_POLL_S
        return True
    finally:
        with contextlib.suppress(zenoh.ZError):  # gone already with its undeclared entity
            listener.undeclare()  # an undeclared callback does not keep the process alive


def _get(
    session: zenoh.Session,
    key: str,
    payload: bytes | None,
    timeout: float,
    target: zenoh.QueryTarget = zenoh.QueryTarget.BEST_MATCHING,
    remote_only: bool = False,
    cancel: zenoh.CancellationToken | None = None,
    sender: str = "",
) -> list[zenoh.Reply]:
    """Every reply to one query (consolidation NONE); ``remote_only`` skips our own session;
    ``sender`` is the id the queryable queues it under.

    Cancelling ``cancel`` ends the wait at once, with the replies that came so far.
    """
    return list(_replies(session, key, payload, timeout, target, remote_only, cancel, sender))


def _replies(
    session: zenoh.Session,
    key: str,
    payload: bytes | None,
    timeout: float,
    target: zenoh.QueryTarget = zenoh.QueryTarget.BEST_MATCHING,
    remote_only: bool = False,
    cancel: zenoh.CancellationToken | None = None,
    sender: str = "",
) -> Iterator[zenoh.Reply]:
    """The replies to one query as they come (see :func:`_get`); a caller that has what it
    needs may stop early instead of waiting for every replier or the timeout."""
    timeout = max(timeout, 0.001)
    try:
        yield from session.get(
            key,
            payload=payload,
            target=target,
            timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            attachment=f"{timeout:.3f};{sender}".encode(),  # the deadline, and who asks
            allowed_destination=zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY,
            cancellation_token=cancel,
        )
    except zenoh.ZError as err:
        # A token being cancelled in another thread can refuse the query before it says
        # is_cancelled (zenoh 1.10): its "Query was cancelled" is the same cancellation.
        if cancel is None or not (cancel.is_cancelled or "cancelled" in str(err)):
            raise


def query_deadline(
    query: zenoh.Query, received: float, longest: float = MAX_DEADLINE
) -> tuple[float, str]:
    """When the caller of a query received at ``received`` (monotonic) stops waiting (at
    most ``longest`` seconds on), and the sender id it states ("" if none)."""
    seconds, sender = DEFAULT_DEADLINE, ""
    if query.attachment is not None:
        with contextlib.suppress(ValueError, UnicodeDecodeError):
            text, _, sender = query.attachment.to_bytes()[:160].decode("ascii").partition(";")
            seconds = float(text)
    if seconds != seconds:  # nan
        seconds = DEFAULT_DEADLINE
    return received + min(max(seconds, 0.0), longest, MAX_DEADLINE), sender[:128]


def _pending(
    query: zenoh.Query, received: float, size: int, longest: float, served: _Served | None = None
) -> _Pending:
    """A query as the backlog keeps it: its deadline and sender from ``query_deadline``."""
    deadline, sender = query_deadline(query, received, longest)
    return _Pending(query, deadline, size, sender, served)


class _Pending(NamedTuple):
    """A query waiting for a serving thread (``served``: which key it came on, if not the
    backlog's own)."""

    query: zenoh.Query
    deadline: float
    size: int
    sender: str = ""
    served: _Served | None = None


class _Backlog:
    """The bounded queue between a queryable's intake thread and its serving threads: the
    earliest deadline is taken first (ties in arrival order), at most ``per_sender`` items
    of one sender wait at once."""

    def __init__(self, items: int, nbytes: int, per_sender: int = PER_SENDER) -> None:
        self._items, self._nbytes, self._per_sender = items, nbytes, per_sender
        self._queue: list[tuple[float, int, _Pending]] = []
        self._arrivals = itertools.count()
        self._senders: Counter[str] = Counter()
        self._bytes = 0
        self._closed = False
        self._ready = threading.Condition()

    def offer(self, item: _Pending) -> bool:
        """Queue item; False (nothing queued) when full, or its sender has enough waiting."""
        with self._ready:
            full = len(self._queue) >= self._items or self._bytes + item.size > self._nbytes
            if full or self._closed or self._senders[item.sender] >= self._per_sender:
                return False
            heapq.heappush(self._queue, (item.deadline, next(self._arrivals), item))
            self._senders[item.sender] += 1
            self._bytes += item.size
            self._ready.notify()
            return True

    def take(self) -> _Pending | None:
        """The item with the earliest deadline, waiting for one; None once closed."""
        with self._ready:
            while not self._queue and not self._closed:
                self._ready.wait()
            if self._closed:
                return None
            _, _, item = heapq.heappop(self._queue)
            self._senders[item.sender] -= 1
            self._bytes -= item.size
            return item

    def undeclare(self) -> None:
        """Wake every serving thread and drop what is queued (its queries go unanswered)."""
        with self._ready:
            self._closed = True
            self._queue.clear()
            self._ready.notify_all()


class _Served(NamedTuple):
    """What one queryable answers with: its kind, key, request type, handler, key check."""

    kind: str
    key: str
    cls: type[wire.Message] | None
    handler: Callable[..., wire.Message | None]
    check_key: Callable[[str, Any], str | None] | None


class _Bus:
    """Shared plumbing of the role clients; not used directly."""

    role: ClassVar[str] = ""

    def __init__(self, session: zenoh.Session, run: str, ident: str | None = None) -> None:
        self.session = session
        self.run = wire.check_run(run)
        self.ident = wire.check_id(ident or str(session.zid()), f"{self.role} id")
        self.rejected: Counter[str] = Counter()
        """Payloads refused, by kind (result, claim, novelty, ...)."""
        self.handler_errors: Counter[str] = Counter()
        """Handler exceptions, by kind."""
        self.busy: Counter[str] = Counter()
        """Queries answered busy (the backlog was full), by kind."""
        self.expired: Counter[str] = Counter()
        """Queries dropped because their caller had stopped waiting, by kind."""
        self._quiet_until: dict[str, float] = {}
        self._entities: list[_Undeclarable] = []
        self._threads: list[threading.Thread] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._queriers: dict[str, zenoh.Querier] = {}
        self._lock = threading.Lock()
        self._closed = False
        """close() was called: a query asked from now on gets no reply (see _ask)."""
        _LIVE.add(self)

    # -- lifecycle

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything this client declared (the session stays open)."""
        _LIVE.discard(self)
        with self._lock:
            self._closed = True
            entities, self._entities = self._entities, []
            threads, self._threads = self._threads, []
            self._publishers.clear()
            self._queriers.clear()
        for entity in reversed(entities):
            with contextlib.suppress(zenoh.ZError):  # already gone with its session
                entity.undeclare()
        for thread in threads:
            thread.join(timeout=2.0)

    def set_run(self, run: str) -> None:
        """Switch to another run; only allowed before anything is declared."""
        with self._lock:
            if self._entities:
                raise BusError(f"set_run({run!r}) after declaring on run {self.run!r}")
            self.run = wire.check_run(run)

    def declare_alive(self) -> None:
        """Declare this process's liveliness token ``nsres/R/alive/<role>/<id>``."""
        token = self.session.liveliness().declare_token(
            wire.alive_key(self.run, self.role, self.ident)
        )
        self._keep(token)

    # -- plumbing

    def _keep(self, entity: _Undeclarable) -> None:
        with self._lock:
            self._entities.append(entity)

    def _publisher(self, key: str, block: bool = True) -> zenoh.Publisher:
        with self._lock:
            if key not in self._publishers:
                congestion = (
                    zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
                )
                self._publishers[key] = self.session.declare_publisher(
                    key, congestion_control=congestion, reliability=zenoh.Reliability.RELIABLE
                )
                self._entities.append(self._publishers[key])
            return self._publishers[key]

    def _querier(self, key: str) -> zenoh.Querier:
        with self._lock:
            if key not in self._queriers:  # kept only to watch whether a queryable matches
                self._queriers[key] = self.session.declare_querier(key)
                self._entities.append(self._queriers[key])
            return self._queriers[key]

    def _own(self, msg: wire.Message) -> bytes:
        if msg.run != self.run:
            raise BusError(f"{msg.TYPE} is for run {msg.run!r}, this bus is for {self.run!r}")
        return msg.to_bytes()

    def _spawn(self, kind: str, entity: Any, fn: Callable[[Any], None]) -> None:
        thread = threading.Thread(
            target=self._drain,
            args=(kind, entity.handler, fn),
            name=f"nsres-{self.role}-{kind}",
            daemon=True,
        )
        with self._lock:
            self._entities.append(entity)
            self._threads.append(thread)
        thread.start()

    def _drain(self, kind: str, items: Iterable[Any], fn: Callable[[Any], None]) -> None:
        for item in items:  # ends when the entity is undeclared or the session closes
            try:
                fn(item)
            except Exception:  # never let one bad item kill the bus thread
                self.handler_errors[kind] += 1
                log.exception("%s: %s handler failed", self.run, kind)

    def _reject(self, kind: str, key: str, reason: str) -> None:
        self.rejected[kind] += 1
        log.warning("%s: rejected %s on %s: %s", self.run, kind, key, reason)

    def _decode(self, kind: str, key: str, payload: bytes, cls: type[M]) -> M | None:
        try:
            msg = cls.from_bytes(payload)
        except wire.WireError as exc:
            self._reject(kind, key, str(exc))
            return None
        if msg.run != self.run:
            self._reject(kind, key, f"message is for run {msg.run!r}, not {self.run!r}")
            return None
        return msg

    # -- pub/sub

    def _subscribe(
        self,
        kind: str,
        key: str,
        cls: type[M],
        handler: Callable[[M, str], None],
        max_bytes: int = wire.MAX_PAYLOAD,
    ) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            sample_key = str(sample.key_expr)
            try:  # a wildcard put (nsres/*/result/w) reaches every subscriber it intersects
                wire.parse_key(sample_key)
            except wire.WireError as exc:
                self._reject(kind, sample_key, str(exc))
                return
            if len(sample.payload) > max_bytes:  # refused before it is decoded
                self._reject(kind, sample_key, self._too_large(cls, len(sample.payload), max_bytes))
                return
            msg = self._decode(kind, sample_key, sample.payload.to_bytes(), cls)
            if msg is not None:
                handler(msg, sample_key)

        entity = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        self._spawn(kind, entity, on_sample)

    def _watch_alive(
        self, role: str, on_join: Callable[[str], None], on_leave: Callable[[str], None]
    ) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                ident = wire.parse_key(sample.key_expr).rest.split("/")[1]
            except wire.WireError as exc:
                self._reject(f"alive-{role}", str(sample.key_expr), str(exc))
                return
            (on_join if sample.kind == zenoh.SampleKind.PUT else on_leave)(ident)

        entity = self.session.liveliness().declare_subscriber(
            wire.alive_role_key(self.run, role),
            zenoh.handlers.FifoChannel(CHANNEL_CAPACITY),
            history=True,
        )
        self._spawn(f"alive-{role}", entity, on_sample)

    @staticmethod
    def _too_large(cls: type[wire.Message] | None, size: int, max_bytes: int) -> str:
        what = cls.TYPE if cls is not None else "query"
        return f"payload of {size} bytes > the {max_bytes} a valid {what} here can take"

    # -- serving queries

    def _serve(
        self,
        kind: str,
        key: str,
        cls: type[M] | None,
        handler: Callable[..., wire.Message | None],
        *,
        workers: int = 1,
        backlog: int = BACKLOG,
        max_bytes: int = wire.MAX_PAYLOAD,
        check_key: Callable[[str, M], str | None] | None = None,
        complete: bool = False,
        max_deadline: float = MAX_DEADLINE,
        also: str | None = None,
    ) -> None:
        """Serve ``key``: one intake thread, a bounded backlog, ``workers`` serving threads.

        A ``complete`` queryable says it answers for the whole key: a BEST_MATCHING query
        (the default) goes to one complete queryable only, instead of to every match. No
        query is kept waiting longer than ``max_deadline``, whatever timeout it states.
        ``also``: a second key (not complete) whose queries share the backlog and threads.
        """
        pending = _Backlog(backlog, BACKLOG_BYTES)
        self._keep(pending)
        serve = _Served(kind, key, cls, handler, check_key)
        for i in range(workers):
            self._start(f"{kind}-{i}", lambda: self._serve_backlog(serve, pending))
        for where, whole in [(key, complete)] + ([(also, False)] if also else []):
            entity = self.session.declare_queryable(
                where, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY), complete=whole
            )
            intake = functools.partial(
                self._intake, serve._replace(key=where), pending=pending, max_bytes=max_bytes,
                max_deadline=max_deadline,
            )  # fmt: skip
            self._spawn(kind, entity, intake)

    def _start(self, name: str, target: Callable[[], None]) -> None:
        thread = threading.Thread(target=target, name=f"nsres-{self.role}-{name}", daemon=True)
        with self._lock:
            self._threads.append(thread)
        thread.start()

    def _intake(
        self,
        serve: _Served,
        query: zenoh.Query,
        *,
        pending: _Backlog,
        max_bytes: int,
        max_deadline: float = MAX_DEADLINE,
    ) -> None:
        """Queue a query for a serving thread, or refuse it at once (too large, or busy)."""
        received = time.monotonic()
        size = len(query.payload) if query.payload is not None else 0
        if size > max_bytes:
            reason = self._too_large(serve.cls, size, max_bytes)
            self._reject(serve.kind, str(query.key_expr), reason)
            self._refuse(query, f"{serve.kind}: {reason}")
        elif not pending.offer(_pending(query, received, size, max_deadline, serve)):
            self.busy[serve.kind] += 1
            count = self.busy[serve.kind]
            self._now_and_then(
                f"busy-{serve.kind}",
                "%s: %s busy: refused %d queries so far (backlog full)",
                self.run, serve.kind, count,
            )  # fmt: skip
            self._refuse(query, f"{wire.BUSY}: {serve.kind} has too many queries waiting")

    def _now_and_then(self, topic: str, message: str, *args: object) -> None:
        """Log a warning the first time, then at most once every LOG_EVERY seconds."""
        now = time.monotonic()
        with self._lock:
            if now < self._quiet_until.get(topic, 0.0):
                return
            self._quiet_until[topic] = now + LOG_EVERY
        log.warning(message, *args)

    def _refuse(self, query: zenoh.Query, reason: str) -> None:
        with query:
            query.reply_err(self._error(reason).to_bytes())

    def _serve_backlog(self, serve: _Served, pending: _Backlog) -> None:
        """Answer queued queries until the backlog closes; drop those nobody waits for."""
        while (item := pending.take()) is not None:
            if time.monotonic() > item.deadline:
                self.expired[serve.kind] += 1
                count = self.expired[serve.kind]
                self._now_and_then(
                    f"expired-{serve.kind}",
                    "%s: %s: dropped a query its caller no longer waits for (%d so far)",
                    self.run, serve.kind, count,
                )  # fmt: skip
                with item.query:
                    continue
            try:
                self._answer(item.served or serve, item.query)
            except Exception:  # never let one query end the serving thread
                self.handler_errors[serve.kind] += 1
                log.exception("%s: %s: answering a query failed", self.run, serve.kind)

    def _answer(self, serve: _Served, query: zenoh.Query) -> None:
        with query:  # finalises the query even if nothing is sent
            reply = self._reply_for(serve, query)
            if reply is None:
                return
            try:
                payload = reply.to_bytes()
            except wire.WireError as exc:  # e.g. above MAX_PAYLOAD
                log.error("%s: cannot send %s reply: %s", self.run, serve.kind, exc)
                reply = self._error(f"{serve.kind}: {exc}")
                payload = reply.to_bytes()
            if isinstance(reply, wire.Error):
                query.reply_err(payload)
            else:  # a wildcard queryable answers on the key it was asked on
                query.reply(serve.key if "*" not in serve.key else query.key_expr, payload)

    def _error(self, reason: str) -> wire.Error:
        return wire.Error(run=self.run, reason=reason[: wire.MAX_TEXT])

    def _reply_for(self, serve: _Served, query: zenoh.Query) -> wire.Message | None:
        kind, key, cls = serve.kind, str(query.key_expr), serve.cls
        if "*" in serve.key:  # asked on a key the wildcard matches: it must be a real one
            try:
                wire.parse_key(key)
            except wire.WireError as exc:
                self._reject(kind, key, str(exc))
                return self._error(f"{kind}: {exc}")
        if cls is None:
            return self._call(kind, serve.handler)
        if query.payload is None:
            self._reject(kind, key, "query has no payload")
            return self._error(f"{kind}: query has no payload (expected {cls.TYPE})")
        try:
            request = cls.from_bytes(query.payload.to_bytes())
        except wire.WireError as exc:
            self._reject(kind, key, str(exc))
            return self._error(f"{kind}: {exc}")
        problem: str | None = f"message is for run {request.run!r}, not {self.run!r}"
        if request.run == self.run:
            problem = serve.check_key(key, request) if serve.check_key else None
        if problem is not None:
            self._reject(kind, key, problem)
            return self._error(f"{kind}: {problem}")
        return self._call(kind, serve.handler, request)

    def _call(
        self, kind: str, handler: Callable[..., wire.Message | None], *args: Any
    ) -> wire.Message | None:
        try:
            reply = handler(*args)
            if reply is not None:
                self._own(reply)  # refuse to answer for another run
            return reply
        except Exception as exc:  # answered as an Error, never raised into zenoh
            self.handler_errors[kind] += 1
            log.exception("%s: %s handler failed", self.run, kind)
            return self._error(f"{kind}: internal error: {exc}")

    # -- asking queries

    def _ask(
        self,
        kind: str,
        key: str,
        request: wire.Message | None,
        cls: type[M],
        timeout: float,
        cancel: zenoh.CancellationToken | None = None,
    ) -> list[M | wire.Error]:
        payload = None if request is None else self._own(request)
        start = time.monotonic()
        if self._closed or not _wait_matched(self._querier(key), timeout, cancel):
            return []  # closed (in another thread, say), or no queryable in time
        out: list[M | wire.Error] = []
        left = timeout - (time.monotonic() - start)
        for reply in _get(self.session, key, payload, left, cancel=cancel, sender=self.ident):
            msg = self._reply_message(kind, key, reply, cls)
            if msg is not None:
                out.append(msg)
        return out

    def _reply_message(
        self, kind: str, key: str, reply: zenoh.Reply, cls: type[M]
    ) -> M | wire.Error | None:
        """One reply decoded: the message, the other side's Error, or None if it was bad."""
        if reply.ok is not None:
            return self._decode(kind, str(reply.ok.key_expr), reply.ok.payload.to_bytes(), cls)
        if reply.err is not None:
            return self._remote_error(kind, key, reply.err.payload.to_bytes())
        return None

    def _ask_every(
        self,
        kind: str,
        key: str,
        request: wire.Message,
        cls: type[M],
        timeout: float,
        remote_only: bool = False,
        enough: Callable[[list[tuple[str, M | wire.Error]]], bool] | None = None,
    ) -> list[tuple[str, M | wire.Error]]:
        """Ask every matching queryable (target ALL); (replier's zenoh id, reply) pairs.

        ``enough(replies so far)``: stop waiting as soon as it is true (else every replier
        or the timeout ends the wait: a queryable gone without a trace makes it the timeout).
        """
        payload = self._own(request)
        out: list[tuple[str, M | wire.Error]] = []
        target = zenoh.QueryTarget.ALL
        for reply in _replies(self.session, key, payload, timeout, target, remote_only,
                              sender=self.ident):  # fmt: skip
            msg = self._reply_message(kind, key, reply, cls)
            if msg is not None:
                replier = reply.replier_id
                out.append((str(replier.zid) if replier is not None else "", msg))
                if enough is not None and enough(out):
                    break
        return out

    def _remote_error(self, kind: str, key: str, payload: bytes) -> wire.Error | None:
        try:
            return wire.Error.from_bytes(payload)
        except wire.WireError:  # zenoh's own "Timeout" and the like: no answer
            log.debug("%s: %s on %s: %r", self.run, kind, key, payload[:200])
            return None

    def _request(
        self,
        kind: str,
        key: str,
        request: wire.Message | None,
        cls: type[M],
        timeout: float,
        cancel: zenoh.CancellationToken | None = None,
    ) -> M | wire.Error | None:
        replies = self._ask(kind, key, request, cls, timeout, cancel)
        if not replies:
            log.debug("%s: no %s reply on %s within %.3g s", self.run, kind, key, timeout)
            return None
        answers = [r for r in replies if not isinstance(r, wire.Error)]
        return (answers or replies)[0]
