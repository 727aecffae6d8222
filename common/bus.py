"""Zenoh plumbing for nsres: command-line options, session opening and role clients.

The algorithm never sees zenoh: services hold a role client (:class:`MasterBus`,
:class:`WorkerBus`, :class:`ArchiveBus`) and call domain verbs on it, such as
``publish_job``, ``claim`` or ``query_novelty``.  All key expressions and messages come from
:mod:`common.wire`.

Threads.  Every subscription and queryable is a zenoh FIFO channel drained by one daemon
thread of ours, so handlers may block without stalling zenoh's network threads; calls to
one handler are sequential.  Handlers therefore run on bus threads, not zenoh's.  Role
clients and session watchers still open at exit are closed by an atexit hook, so a process
that forgets :meth:`close` still exits cleanly.

Bad input.  A payload that fails to decode is never passed to a handler: it is logged once
(logger ``nsres.bus``), counted in ``bus.rejected[kind]`` and, for a query, answered with a
:class:`wire.Error`.  Handler exceptions are logged with a traceback, counted in
``bus.handler_errors[kind]`` and, for a query, answered with an Error.

Queries.  Every query has an explicit timeout and uses consolidation NONE.  A query verb
first waits (within its timeout) for a matching queryable to be reachable, then asks.  It
returns the reply message (a valid answer before any Error, should several answer); the
other side's :class:`wire.Error` if it refused; or None if nothing answered within the
timeout.  It never raises for a missing peer, so callers retry in their own loop.
:func:`discover_runs` returns a possibly empty list.

Serving.  A query carries its timeout as its attachment (ASCII seconds).  One thread per
queryable takes queries off zenoh's channel, refuses at once those too large for the kind
and, when its bounded backlog is full, answers ``Error("busy: ...")``; ``workers`` threads
answer the rest in order, dropping unanswered (and counting in ``bus.expired``) each query
whose caller has stopped waiting.  A query without a timeout is worth
:data:`DEFAULT_DEADLINE` seconds.

Measured with eclipse-zenoh 1.10.2:

- Client mode with ``connect/timeout_ms: -1``: ``zenoh.open`` blocks until the router is
  reachable (the GIL is released), so :func:`open_session` opens in a thread and logs while
  it waits.  Without that setting it raises ZError at once.  Peer mode: ``zenoh.open``
  returns after ~0.5 s unconnected and retries in the background, so :func:`open_session`
  then waits for the first transport.  Both reconnect by themselves after a router restart.
- Limits: max message size 1 GiB (``transport/link/rx/max_message_size``); batch size
  65535 (bigger messages are fragmented).  Under CongestionControl.DROP fragments wait at
  most 50 ms before being dropped, so jobs and results use BLOCK; a link blocked 5 s closes.
- A querier's matching status sees remote queryables on a concrete key, not on a wildcard.
- *Callback* subscribers, queryables and listeners keep a process alive until their session
  closes; a daemon thread woken inside zenoh during interpreter shutdown aborts the process.
"""

from __future__ import annotations

import argparse
import atexit
import collections
import contextlib
import json
import logging
import os
import re
import threading
import time
import weakref
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, Final, NamedTuple, Protocol, Self, TypeVar

import zenoh

from common import wire

log = logging.getLogger("nsres.bus")

ENV_CONNECT: Final = "NSRES_CONNECT"
ENV_LISTEN: Final = "NSRES_LISTEN"
ENV_MODE: Final = "NSRES_MODE"
ENV_ZENOH_CONFIG: Final = "NSRES_ZENOH_CONFIG"
ENV_ROUTER_TIMEOUT: Final = "NSRES_ROUTER_TIMEOUT"

QUERY_TIMEOUT: Final = 5.0
"""Default seconds to wait for spec, job, claim and info replies."""

ARCHIVE_TIMEOUT: Final = 30.0
"""Default seconds to wait for novelty and archive-add replies (they may hit the disk)."""

WAIT_LOG_PERIOD: Final = 5.0
"""Seconds between "waiting for router" log lines."""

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

LOG_EVERY: Final = 10.0
"""Seconds between two log lines about the same recurring event (busy, expired queries)."""

MAX_ARRAYS_PAYLOAD: Final = wire.MAX_INFLATE + wire.MAX_INFLATE // 1000 + 2**16
"""Largest valid NoveltyQuery or ArchiveAdd: packed BCs of MAX_INFLATE bytes, and a header."""

_PROTOCOLS: Final = frozenset(
    {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock"}
)
_IP_PROTOCOLS: Final = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_ENDPOINT_RE = re.compile(r"(?P<proto>[a-z0-9-]+)/(?P<addr>[^?#]+)(?P<meta>[?#].*)?")
_HOST_PORT_RE = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%a-z]+\]|[^:\[\]]+):(?P<port>\d{1,5})")

M = TypeVar("M", bound=wire.Message)

_LIVE: weakref.WeakSet[Any] = weakref.WeakSet()  # LinkWatch and role clients not yet closed


@atexit.register
def _close_all_at_exit() -> None:
    """Stop our channel threads before interpreter shutdown.

    A daemon thread woken inside zenoh while the interpreter finalises aborts the whole
    process ("FATAL: exception not rethrown", SIGABRT); closing first lets them end.
    """
    for item in list(_LIVE):
        with contextlib.suppress(Exception):
            item.close()


class BusError(RuntimeError):
    """The bus was used wrongly, or a peer broke the protocol."""


class NoRouterError(BusError):
    """No connect endpoint answered within the session's connect timeout."""


class ZenohArgsError(ValueError):
    """A zenoh command-line option or environment variable is invalid."""


# ---------------------------------------------------------------------------- configuration


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """Add --connect, --listen, --mode, --cfg and --zenoh-config to a command."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable; "
        f"env {ENV_CONNECT}, comma-separated)",
    )
    group.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; env {ENV_LISTEN})",
    )
    group.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=None,
        help=f"zenoh session mode (env {ENV_MODE}; default peer)",
    )
    group.add_argument(
        "--cfg",
        metavar="KEY:JSON5",
        action="append",
        default=[],
        help="raw zenoh config override, e.g. "
        "transport/shared_memory/enabled:true (repeatable, applied last)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help=f"zenoh JSON5 config file used as the base (env {ENV_ZENOH_CONFIG})",
    )
    group.add_argument(
        "--router-timeout",
        metavar="SECONDS",
        default=None,
        help="give up at start when no --connect endpoint answers within SECONDS "
        f"(env {ENV_ROUTER_TIMEOUT}; default: keep waiting)",
    )


def check_endpoint(text: str, source: str, listen: bool = False) -> str:
    """Return ``text`` if it looks like a zenoh endpoint, else raise naming ``source``."""
    match = _ENDPOINT_RE.fullmatch(text.strip())
    problem = None
    if match is None or match["proto"] not in _PROTOCOLS:
        problem = f"expected PROTO/ADDRESS with PROTO in {', '.join(sorted(_PROTOCOLS))}"
    elif match["proto"] in _IP_PROTOCOLS:
        host_port = _HOST_PORT_RE.fullmatch(match["addr"])
        lowest = 0 if listen else 1
        if host_port is None or not lowest <= int(host_port["port"]) <= 65535:
            problem = f"expected {match['proto']}/HOST:PORT with PORT in {lowest}..65535"
    if problem:
        raise ZenohArgsError(f"{source} {text!r}: {problem}, e.g. tcp/192.168.1.10:7447")
    return text.strip()


def _endpoints(cli: list[str] | None, env: str, flag: str, listen: bool) -> list[str] | None:
    if cli:
        return [check_endpoint(e, flag, listen) for e in cli]
    raw = os.environ.get(env, "").strip()
    if not raw:
        return None
    return [check_endpoint(e, env, listen) for e in raw.split(",") if e.strip()]


def _insert_json5(conf: zenoh.Config, key: str, text: str, source: str) -> None:
    try:
        conf.insert_json5(key, text)
    except zenoh.ZError as exc:
        raise ZenohArgsError(f"{source}: zenoh rejected {key}={text}: {exc}") from None


def _insert(conf: zenoh.Config, key: str, value: Any, source: str) -> None:
    _insert_json5(conf, key, json.dumps(value), source)


def _base_config(args: argparse.Namespace) -> zenoh.Config:
    path = getattr(args, "zenoh_config", None) or os.environ.get(ENV_ZENOH_CONFIG)
    if not path:
        return zenoh.Config()
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ZenohArgsError(f"--zenoh-config {path!r}: {exc}") from None


def _mode(args: argparse.Namespace, conf: zenoh.Config) -> str:
    mode = getattr(args, "mode", None) or os.environ.get(ENV_MODE)
    if mode is None:
        return json.loads(conf.get_json("mode")) or "peer"
    if mode not in ("peer", "client", "router"):
        raise ZenohArgsError(f"{ENV_MODE} {mode!r}: expected peer, client or router")
    return mode


def _apply_defaults(conf: zenoh.Config, mode: str) -> None:
    _insert(conf, "transport/shared_memory/enabled", False, "defaults")
    _insert(
        conf,
        "connect/retry",
        {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2},
        "defaults",
    )
    if int(json.loads(conf.get_json("transport/link/rx/max_message_size"))) < wire.MAX_PAYLOAD:
        _insert(conf, "transport/link/rx/max_message_size", wire.MAX_PAYLOAD, "defaults")
    if mode == "client":  # wait for the router forever instead of failing at start
        _insert(conf, "connect/timeout_ms", -1, "defaults")
        _insert(conf, "connect/exit_on_failure", False, "defaults")


def _router_timeout(args: argparse.Namespace) -> float | None:
    """--router-timeout (or its env variable) in seconds, None for "keep waiting"."""
    flag = getattr(args, "router_timeout", None)
    value = flag if flag is not None else os.environ.get(ENV_ROUTER_TIMEOUT)
    if value is None or value == "":
        return None
    source = "--router-timeout" if flag is not None else ENV_ROUTER_TIMEOUT
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not 0.0 < seconds < 1e9:  # also rejects nan and inf
        raise ZenohArgsError(f"{source} {value!r}: expected a number of seconds > 0")
    return seconds


def limit_rx(conf: zenoh.Config, nbytes: int) -> int:
    """Make the session drop any message above nbytes before reassembling it; the limit set.

    A service that never receives large messages (the master takes results and claims, the
    archive queries of at most MAX_ARRAYS_PAYLOAD) so never holds a forged huge one.
    """
    key = "transport/link/rx/max_message_size"
    limit = min(int(json.loads(conf.get_json(key))), max(int(nbytes), 2**16))
    _insert(conf, key, limit, "limit_rx")
    return limit


def give_up_after(conf: zenoh.Config, seconds: float) -> None:
    """Zenoh's own connect timeout: opening fails (NoRouterError) if no endpoint answers."""
    _insert(conf, "connect/timeout_ms", max(1, round(1000 * seconds)), "--router-timeout")
    _insert(conf, "connect/exit_on_failure", True, "--router-timeout")


def _apply_cfg(conf: zenoh.Config, items: Iterable[str]) -> None:
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ZenohArgsError(f"--cfg {item!r}: expected KEY:JSON5VALUE")
        _insert_json5(conf, key, value, f"--cfg {item!r}")


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the zenoh Config: file, then nsres defaults, flags/env, --cfg; multicast off."""
    conf = _base_config(args)
    mode = _mode(args, conf)
    _insert(conf, "mode", mode, "--mode")
    _apply_defaults(conf, mode)
    connect = _endpoints(getattr(args, "connect", None), ENV_CONNECT, "--connect", False)
    listen = _endpoints(getattr(args, "listen", None), ENV_LISTEN, "--listen", True)
    if connect is not None:
        _insert(conf, "connect/endpoints", connect, "--connect")
    if listen is not None:
        _insert(conf, "listen/endpoints", listen, "--listen")
    timeout = _router_timeout(args)
    if timeout is not None:
        give_up_after(conf, timeout)
    _apply_cfg(conf, getattr(args, "cfg", None) or [])
    _insert(conf, "scouting/multicast/enabled", False, "defaults")  # always: no surprises
    return conf


# ---------------------------------------------------------------------------- sessions


def connect_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a config connects to (plain strings)."""
    raw = json.loads(conf.get_json("connect/endpoints"))
    if isinstance(raw, dict):  # per-mode form {router: [...], peer: [...], client: [...]}
        mode = json.loads(conf.get_json("mode")) or "peer"
        raw = raw.get(mode, [])
    return [str(e) for e in raw]


def is_connected(session: zenoh.Session) -> bool:
    """True if the session currently has a transport to at least one router or peer."""
    return bool(session.info.routers_zid() or session.info.peers_zid())


class LinkWatch:
    """Logs when a session gains or loses its routers and peers; lives as long as it.

    Logs "connected to router <zid>" and "lost router <zid>, reconnecting" (or peer), and
    lets callers wait until some transport is up.
    """

    def __init__(
        self, session: zenoh.Session, name: str, logger: logging.Logger, reconnects: bool = True
    ) -> None:
        self.name, self._log, self._reconnects = name, logger, reconnects
        self._remotes: dict[str, str] = {}
        self._lock = threading.Lock()
        self._up = threading.Event()
        self._listener = session.info.declare_transport_events_listener(
            zenoh.handlers.FifoChannel(64), history=True
        )
        self._thread = threading.Thread(target=self._run, name=f"nsres-links-{name}", daemon=True)
        self._thread.start()
        _LIVE.add(self)

    def _run(self) -> None:
        for event in self._listener.handler:
            self._on_event(event)

    def _on_event(self, event: zenoh.TransportEvent) -> None:
        zid, what = str(event.transport.zid), str(event.transport.whatami).lower()
        with self._lock:
            if event.kind == zenoh.SampleKind.PUT:
                self._remotes[zid] = what
                self._log.info("%s: connected to %s %s", self.name, what, zid)
            else:
                self._remotes.pop(zid, None)
                left = ", reconnecting" if self._reconnects and not self._remotes else ""
                self._log.warning("%s: lost %s %s%s", self.name, what, zid, left)
            if self._remotes:
                self._up.set()
            else:
                self._up.clear()

    @property
    def connected(self) -> bool:
        """True while at least one router or peer is connected."""
        return self._up.is_set()

    def wait_connected(self, timeout: float | None = None) -> bool:
        """Wait until connected; False on timeout."""
        return self._up.wait(timeout)

    def close(self) -> None:
        """Stop watching."""
        _LIVE.discard(self)
        with contextlib.suppress(zenoh.ZError):
            self._listener.undeclare()
        self._thread.join(timeout=2.0)


def _open_in_thread(
    conf: zenoh.Config,
    name: str,
    logger: logging.Logger,
    endpoints: list[str],
    log_every: float,
    start: float,
) -> zenoh.Session:
    box: dict[str, Any] = {}
    done = threading.Event()

    def target() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except Exception as exc:  # re-raised in the caller's thread
            box["error"] = exc
        finally:
            done.set()

    threading.Thread(target=target, name=f"nsres-open-{name}", daemon=True).start()
    _wait_logging(done.wait, name, logger, endpoints, log_every, start)
    if "error" in box:
        raise _open_failure(conf, name, endpoints, box["error"]) from box["error"]
    return box["session"]


def _open_failure(
    conf: zenoh.Config, name: str, endpoints: list[str], error: Exception
) -> BusError:
    """Why zenoh.open failed, in one line without zenoh's source locations."""
    reason = re.sub(r" at \S+\.rs:\d+\.?", "", str(error)).strip()
    timeout_ms = json.loads(conf.get_json("connect/timeout_ms"))
    if "Unable to connect" in reason and isinstance(timeout_ms, int | float) and timeout_ms > 0:
        return NoRouterError(
            f"{name}: no router answered at {', '.join(endpoints)} within "
            f"{timeout_ms / 1000:g} s; giving up"
        )
    return BusError(f"{name}: cannot open zenoh session: {reason}")


def _wait_logging(
    wait: Callable[[float], bool],
    name: str,
    logger: logging.Logger,
    endpoints: list[str],
    log_every: float,
    start: float,
) -> None:
    where = ", ".join(endpoints) or "(no endpoints)"
    while not wait(log_every):
        logger.warning(
            "%s: waiting for router at %s: unreachable, retrying (%.1f s)",
            name,
            where,
            time.monotonic() - start,
        )


def open_session(
    conf: zenoh.Config,
    name: str,
    logger: logging.Logger | None = None,
    *,
    wait: bool = True,
    log_every: float = WAIT_LOG_PERIOD,
) -> zenoh.Session:
    """Open a session, logging "waiting for router at ..." until its endpoints answer.

    With ``wait`` (default) and connect endpoints configured, returns only once a router
    or peer is connected, whatever the mode.  Connection changes are logged for the
    session's lifetime (see :class:`LinkWatch`).
    """
    logger = logger or log
    endpoints, start = connect_endpoints(conf), time.monotonic()
    session = _open_in_thread(conf, name, logger, endpoints, log_every, start)
    watch = LinkWatch(session, name, logger, reconnects=bool(endpoints))
    if wait and endpoints:
        _wait_logging(watch.wait_connected, name, logger, endpoints, log_every, start)
    logger.info(
        "%s: zenoh session %s open (routers %d, peers %d)",
        name,
        session.zid(),
        len(session.info.routers_zid()),
        len(session.info.peers_zid()),
    )
    return session


# ---------------------------------------------------------------------------- role clients


class _Undeclarable(Protocol):
    def undeclare(self) -> None: ...


class _Matchable(Protocol):
    @property
    def matching_status(self) -> Any: ...

    def declare_matching_listener(self, handler: Any) -> Any: ...


def _wait_matched(entity: _Matchable, timeout: float) -> bool:
    """Wait until a publisher/querier has a match (subscriber/queryable); False on timeout."""
    if entity.matching_status.matching:
        return True
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda s: s.matching and matched.set())
    try:  # re-check: a match may have come between the first check and the declaration
        return entity.matching_status.matching or matched.wait(max(timeout, 0.0))
    finally:
        listener.undeclare()  # an undeclared callback does not keep the process alive


def _get(
    session: zenoh.Session, key: str, payload: bytes | None, timeout: float
) -> list[zenoh.Reply]:
    timeout = max(timeout, 0.001)
    return list(
        session.get(
            key,
            payload=payload,
            timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            attachment=f"{timeout:.3f}".encode(),  # the queryable's deadline
        )
    )


def query_deadline(query: zenoh.Query, received: float) -> float:
    """When the caller of a query received at ``received`` (monotonic) stops waiting."""
    seconds = DEFAULT_DEADLINE
    if query.attachment is not None:
        with contextlib.suppress(ValueError, UnicodeDecodeError):
            seconds = float(query.attachment.to_bytes()[:32].decode("ascii"))
    if seconds != seconds:  # nan
        seconds = DEFAULT_DEADLINE
    return received + min(max(seconds, 0.0), MAX_DEADLINE)


class _Pending(NamedTuple):
    """A query waiting for a serving thread."""

    query: zenoh.Query
    deadline: float
    size: int


class _Backlog:
    """The bounded queue between a queryable's intake thread and its serving threads."""

    def __init__(self, items: int, nbytes: int) -> None:
        self._items, self._nbytes = items, nbytes
        self._queue: collections.deque[_Pending] = collections.deque()
        self._bytes = 0
        self._closed = False
        self._ready = threading.Condition()

    def offer(self, item: _Pending) -> bool:
        """Queue item; False (nothing queued) when full."""
        with self._ready:
            full = len(self._queue) >= self._items or self._bytes + item.size > self._nbytes
            if full or self._closed:
                return False
            self._queue.append(item)
            self._bytes += item.size
            self._ready.notify()
            return True

    def take(self) -> _Pending | None:
        """The oldest item, waiting for one; None once closed."""
        with self._ready:
            while not self._queue and not self._closed:
                self._ready.wait()
            if self._closed:
                return None
            item = self._queue.popleft()
            self._bytes -= item.size
            return item

    def undeclare(self) -> None:
        """Wake every serving thread and drop what is queued (its queries go unanswered)."""
        with self._ready:
            self._closed = True
            self._queue.clear()
            self._ready.notify_all()


def discover_runs(
    session: zenoh.Session, timeout: float = QUERY_TIMEOUT, run: str | None = None
) -> list[wire.Spec]:
    """Specs of the runs served on the network now (only ``run`` if given).

    For one run, waits up to ``timeout`` for its master; for all runs it returns whatever
    answers (zenoh 1.10 does not report remote matches for a wildcard querier).
    """
    key = wire.all_specs_key() if run is None else wire.spec_key(run)
    start = time.monotonic()
    if run is not None:
        querier = session.declare_querier(key)
        try:
            if not _wait_matched(querier, timeout):
                return []
        finally:
            querier.undeclare()
    specs = []
    for reply in _get(session, key, None, timeout - (time.monotonic() - start)):
        if reply.ok is None:
            continue
        try:
            specs.append(wire.Spec.from_bytes(reply.ok.payload.to_bytes()))
        except wire.WireError as exc:
            log.warning("discover: rejected spec on %s: %s", reply.ok.key_expr, exc)
    return specs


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
            ident = wire.parse_key(sample.key_expr).rest.split("/")[1]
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
    ) -> None:
        """Serve ``key``: one intake thread, a bounded backlog, ``workers`` serving threads."""
        entity = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        pending = _Backlog(backlog, BACKLOG_BYTES)
        self._keep(pending)
        serve = _Served(kind, key, cls, handler, check_key)
        for i in range(workers):
            self._start(f"{kind}-{i}", lambda: self._serve_backlog(serve, pending))
        self._spawn(kind, entity, lambda query: self._intake(serve, query, pending, max_bytes))

    def _start(self, name: str, target: Callable[[], None]) -> None:
        thread = threading.Thread(target=target, name=f"nsres-{self.role}-{name}", daemon=True)
        with self._lock:
            self._threads.append(thread)
        thread.start()

    def _intake(
        self, serve: _Served, query: zenoh.Query, pending: _Backlog, max_bytes: int
    ) -> None:
        """Queue a query for a serving thread, or refuse it at once (too large, or busy)."""
        received = time.monotonic()
        size = len(query.payload) if query.payload is not None else 0
        if size > max_bytes:
            reason = self._too_large(serve.cls, size, max_bytes)
            self._reject(serve.kind, str(query.key_expr), reason)
            self._refuse(query, f"{serve.kind}: {reason}")
        elif not pending.offer(_Pending(query, query_deadline(query, received), size)):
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
                self._answer(serve, item.query)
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
        problem = f"message is for run {request.run!r}, not {self.run!r}"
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
        self, kind: str, key: str, request: wire.Message | None, cls: type[M], timeout: float
    ) -> list[M | wire.Error]:
        payload = None if request is None else self._own(request)
        start = time.monotonic()
        if not _wait_matched(self._querier(key), timeout):
            return []
        out: list[M | wire.Error] = []
        for reply in _get(self.session, key, payload, timeout - (time.monotonic() - start)):
            if reply.ok is not None:
                msg = self._decode(kind, str(reply.ok.key_expr), reply.ok.payload.to_bytes(), cls)
            else:
                msg = self._remote_error(kind, key, reply.err.payload.to_bytes())
            if msg is not None:
                out.append(msg)
        return out

    def _remote_error(self, kind: str, key: str, payload: bytes) -> wire.Error | None:
        try:
            return wire.Error.from_bytes(payload)
        except wire.WireError:  # zenoh's own "Timeout" and the like: no answer
            log.debug("%s: %s on %s: %r", self.run, kind, key, payload[:200])
            return None

    def _request(
        self, kind: str, key: str, request: wire.Message | None, cls: type[M], timeout: float
    ) -> M | wire.Error | None:
        replies = self._ask(kind, key, request, cls, timeout)
        if not replies:
            log.debug("%s: no %s reply on %s within %.3g s", self.run, kind, key, timeout)
            return None
        answers = [r for r in replies if not isinstance(r, wire.Error)]
        return (answers or replies)[0]


class _NoveltyClient(_Bus):
    def query_novelty(
        self, query: wire.NoveltyQuery, timeout: float = ARCHIVE_TIMEOUT
    ) -> wire.NoveltyReply | wire.Error | None:
        """Ask the archive for the novelty of ``query.bcs`` (one entry per BC)."""
        reply = self._request(
            "novelty", wire.novelty_key(self.run), query, wire.NoveltyReply, timeout
        )
        if isinstance(reply, wire.NoveltyReply) and reply.knn.size != len(query.bcs):
            raise BusError(
                f"{self.run}: archive answered {reply.knn.size} novelties for {len(query.bcs)} BCs"
            )
        return reply


class MasterBus(_NoveltyClient):
    """The master's side: spec and jobs out, claims and results in, archive queries."""

    role = "master"

    def __init__(self, session: zenoh.Session, run: str) -> None:
        super().__init__(session, run)
        self._workers: set[str] = set()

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

        def join(worker: str) -> None:
            with self._lock:
                self._workers.add(worker)
            if on_join is not None:
                on_join(worker)

        def leave(worker: str) -> None:
            with self._lock:
                self._workers.discard(worker)
            if on_leave is not None:
                on_leave(worker)

        self._watch_alive("worker", join, leave)

    def alive_workers(self) -> frozenset[str]:
        """Workers alive now, as seen by :meth:`watch_workers`."""
        with self._lock:
            return frozenset(self._workers)

    def wait_job_listeners(self, timeout: float) -> bool:
        """Wait until some subscriber (a worker) matches the job key; False on timeout."""
        return _wait_matched(self._publisher(wire.job_key(self.run)), timeout)

    def wait_for_archive(self, timeout: float) -> bool:
        """Wait until the archive's novelty queryable is reachable; False on timeout."""
        return _wait_matched(self._querier(wire.novelty_key(self.run)), timeout)

    def add_to_archive(
        self, add: wire.ArchiveAdd, timeout: float = ARCHIVE_TIMEOUT
    ) -> wire.ArchiveAck | wire.Error | None:
        """Store a BC at ``add.index``; the ack comes once the archive has written it."""
        return self._request(
            "archive-add", wire.archive_add_key(self.run), add, wire.ArchiveAck, timeout
        )

    def archive_info(self, timeout: float = QUERY_TIMEOUT) -> wire.ArchiveInfo | wire.Error | None:
        """Ask the archive for its size, k and path."""
        return self._request(
            "archive-info", wire.archive_info_key(self.run), None, wire.ArchiveInfo, timeout
        )

    def publish_status(self, status: wire.Status) -> None:
        """Publish progress (best effort: dropped rather than stalling the master)."""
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

    def discover_runs(
        self, timeout: float = QUERY_TIMEOUT, run: str | None = None
    ) -> list[wire.Spec]:
        """Specs of every run on the network (or only ``run``); see :func:`discover_runs`."""
        return discover_runs(self.session, timeout, run)

    def fetch_spec(self, timeout: float = QUERY_TIMEOUT) -> wire.Spec | wire.Error | None:
        """Ask the master for this run's Spec."""
        return self._request("spec", wire.spec_key(self.run), None, wire.Spec, timeout)

    def fetch_current_job(self, timeout: float = QUERY_TIMEOUT) -> wire.Job | None:
        """Ask the master for its current Job; None if it has none or did not answer."""
        reply = self._request(
            "current-job", wire.current_job_key(self.run), None, wire.Job, timeout
        )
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
        self, job_id: int, max_tasks: int, timeout: float = QUERY_TIMEOUT
    ) -> wire.Grant | wire.Error | None:
        """Ask the master for up to ``max_tasks`` tasks of ``job_id`` (on ``claim/<id>``)."""
        request = wire.Claim(run=self.run, worker=self.ident, job_id=job_id, max_tasks=max_tasks)
        key = wire.claim_key(self.run, self.ident)
        return self._request("claim", key, request, wire.Grant, timeout)

    def master_says_done(self, timeout: float = QUERY_TIMEOUT) -> bool | None:
        """Whether the run is over: True if no master serves it or the master says it ended,
        False if the master serves a job, None if it did not say (no job yet, no answer)."""
        key = wire.current_job_key(self.run)
        if not _wait_matched(self._querier(key), min(1.0, timeout)):  # a fresh querier learns
            return True
        reply = self._request("current-job", key, None, wire.Job, timeout)
        if isinstance(reply, wire.Error):
            return reply.reason.startswith(wire.RUN_OVER)
        return False if isinstance(reply, wire.Job) else None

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
    """The archive's side: novelty, add and info queryables."""

    role = "archive"

    def serve_novelty(
        self,
        handler: Callable[[wire.NoveltyQuery], wire.NoveltyReply | wire.Error],
        workers: int = 1,
        backlog: int = BACKLOG,
    ) -> None:
        """Answer each NoveltyQuery with ``handler(query)``, on ``workers`` threads at once."""
        self._serve(
            "novelty", wire.novelty_key(self.run), wire.NoveltyQuery, handler,
            workers=workers, backlog=backlog, max_bytes=MAX_ARRAYS_PAYLOAD,
        )  # fmt: skip

    def serve_add(self, handler: Callable[[wire.ArchiveAdd], wire.ArchiveAck | wire.Error]) -> None:
        """Answer each ArchiveAdd with ``handler(add)``, which must write durably first."""
        self._serve(
            "archive-add", wire.archive_add_key(self.run), wire.ArchiveAdd, handler,
            max_bytes=MAX_ARRAYS_PAYLOAD,
        )  # fmt: skip

    def serve_info(self, handler: Callable[[], wire.ArchiveInfo]) -> None:
        """Answer info queries with ``handler()``."""
        self._serve("archive-info", wire.archive_info_key(self.run), None, handler)
