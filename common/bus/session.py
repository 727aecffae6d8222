"""Opening zenoh sessions: wait for the router while logging, watch the links, close at exit.

Measured with eclipse-zenoh 1.10.2:

- Client mode with ``connect/timeout_ms: -1``: ``zenoh.open`` blocks until the router is
  reachable (the GIL is released), so :func:`open_session` opens in a thread and logs while
  it waits.  Without that setting it raises ZError at once.  Peer mode: ``zenoh.open``
  returns after ~0.5 s unconnected and retries in the background, so :func:`open_session`
  then waits for the first transport.  Both reconnect by themselves after a router restart.
- *Callback* subscribers, queryables and listeners keep a process alive until their session
  closes; a daemon thread woken inside zenoh during interpreter shutdown aborts the process.
  So role clients and link watchers still open at exit are closed by an atexit hook, and a
  process that forgets ``close()`` still exits cleanly.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import re
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any, Final

import zenoh

from common.bus.config import config_mode, connect_endpoints, give_up_after, zenoh_config

log = logging.getLogger("nsres.bus")

WAIT_LOG_PERIOD: Final = 5.0
"""Seconds between "waiting for router" log lines."""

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


class ConnectError(BusError):
    """No router or peer could be reached within the time :func:`open_bounded` was given."""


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
    reason = _reason(error)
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


def open_bounded(
    conf: zenoh.Config, name: str, timeout: float | None, logger: logging.Logger | None = None
) -> zenoh.Session:
    """Open a session; with ``timeout``, raise ConnectError if no router answers in time.

    Without a timeout this waits for the router as every service does (logging while it
    waits).  With one, client mode gives up after ``timeout`` seconds, and peer mode waits
    at most that long for its first transport.  For tools that look and leave (status,
    spy, health).
    """
    if timeout is None:
        return open_session(conf, name, logger)
    endpoints = connect_endpoints(conf)
    where = ", ".join(endpoints) or "(no --connect endpoint)"
    mode = config_mode(conf)
    if mode == "client":
        give_up_after(conf, timeout)
    try:
        session = open_session(conf, name, logger, wait=False)
    except NoRouterError:
        raise ConnectError(f"no router answered at {where} within {timeout:g} s") from None
    except BusError as exc:
        raise ConnectError(str(exc)) from None
    if endpoints and mode != "client":
        quiet = logging.getLogger(f"nsres.{name}.link")
        quiet.setLevel(logging.ERROR)
        watch = LinkWatch(session, name, quiet)
        try:
            if not watch.wait_connected(timeout):
                session.close()
                raise ConnectError(f"no router or peer answered at {where} within {timeout:g} s")
        finally:
            watch.close()
    return session


def open_router(endpoints: list[str]) -> zenoh.Session:
    """A router session in this process, listening on ``endpoints``; BusError in one line
    (e.g. a port already in use).  It logs nothing: its clients do."""
    try:
        return zenoh.open(zenoh_config("router", listen=endpoints))
    except zenoh.ZError as exc:
        where = ", ".join(endpoints)
        raise BusError(f"cannot start the router on {where}: {_reason(exc)}") from None


def _reason(error: Exception) -> str:
    """A zenoh error in one line, without zenoh's source locations."""
    return re.sub(r" at \S+\.rs:\d+\.?", "", str(error)).strip()
