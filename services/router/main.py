"""``nsres router``: a zenoh session in router mode, so no external zenohd is needed.

It listens on loopback (``tcp/127.0.0.1:7447``) unless told otherwise by ``--listen``,
``NSRES_LISTEN`` or the listen endpoints of a ``--zenoh-config`` file.  The bus has no
authentication of its own: anyone who reaches it can steer the run, so listen on other
interfaces only on a trusted network or with the TLS and access control of docs/security.md.

With ``--connect tcp/CENTRAL:7447`` it is a *host router*: it joins the central router and
serves the clients of its own machine, which connect to it on loopback.  A publication then
crosses the network once per host instead of once per worker (docs/deploy.md, "A router per
host").  It listens and serves its local clients at once, while it waits for the central
router, and rejoins it when it comes back.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Final

import zenoh

from common.bus import (
    ENV_MODE,
    WAIT_LOG_PERIOD,
    ZenohArgsError,
    connect_endpoints,
    listen_endpoints,
    open_session,
    set_listen,
    zenoh_config_from_args,
)
from services.signals import Shutdown

log = logging.getLogger("nsres.router")

DEFAULT_LISTEN: Final = "tcp/127.0.0.1:7447"
"""Loopback only: other machines need an explicit --listen (e.g. tcp/0.0.0.0:7447)."""


def router_config(args: argparse.Namespace) -> tuple[zenoh.Config, list[str]]:
    """The router's zenoh config and its listen endpoints (loopback unless told otherwise).

    Always router mode: a mode from ``NSRES_MODE`` (say ``client``, set for the workers of
    the same machine) is ignored with a warning; another ``--mode`` is refused.
    """
    if args.mode not in (None, "router"):
        if args.mode != os.environ.get(ENV_MODE):
            raise ZenohArgsError(
                f"--mode {args.mode}: nsres router always runs in router mode; leave --mode"
                " out (its clients take --mode client)"
            )
        log.warning("nsres router runs in router mode; ignoring %s=%s", ENV_MODE, args.mode)
    args.mode = "router"
    conf = zenoh_config_from_args(args)
    endpoints = listen_endpoints(conf)
    if endpoints is None:
        endpoints = [DEFAULT_LISTEN]
        set_listen(conf, endpoints)
    return conf, endpoints


def wait_upstream(
    session: zenoh.Session,
    endpoints: list[str],
    stop: threading.Event,
    log_every: float = WAIT_LOG_PERIOD,
) -> bool:
    """Wait until another router is connected, warning every ``log_every`` seconds; False
    if ``stop`` came first."""
    start = time.monotonic()
    next_note = start + log_every
    while not session.info.routers_zid():
        if stop.wait(0.1):
            return False
        if time.monotonic() >= next_note:
            log.warning(
                "router: waiting for router at %s: unreachable, retrying (%.1f s)",
                ", ".join(endpoints),
                time.monotonic() - start,
            )
            next_note += log_every
    return True


@dataclass(frozen=True)
class RouterSettings:
    """What the router says it listens on (the zenoh config holds the endpoints)."""

    endpoints: list[str]
    """Its listen endpoints, as ``router_config`` resolved them."""


def main(conf: zenoh.Config, settings: RouterSettings) -> int:
    """Route until SIGINT or SIGTERM."""
    endpoints = settings.endpoints
    upstream = connect_endpoints(conf)
    shutdown = Shutdown("router").install()
    # no waiting in open_session: a host router serves its local clients meanwhile
    with open_session(conf, "router", wait=False) as session:
        shutdown.opened()
        log.info("zenoh router listening on %s", ", ".join(endpoints))
        if upstream:
            log.info("joining the router at %s", ", ".join(upstream))
            wait_upstream(session, upstream, shutdown.event)
        elif endpoints == [DEFAULT_LISTEN]:
            log.info("loopback only: pass --listen tcp/0.0.0.0:7447 to let other machines in")
        shutdown.event.wait()
    return 0
