"""``nsres router``: a zenoh session in router mode, so no external zenohd is needed.

It listens on loopback (``tcp/127.0.0.1:7447``) unless told otherwise by ``--listen``,
``NSRES_LISTEN`` or the listen endpoints of a ``--zenoh-config`` file.  The bus has no
authentication of its own: anyone who reaches it can steer the run, so listen on other
interfaces only on a trusted network or with the TLS and access control of docs/security.md.
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Final

import zenoh

from common.bus import open_session, zenoh_config_from_args
from services.signals import Shutdown

log = logging.getLogger("nsres.router")

DEFAULT_LISTEN: Final = "tcp/127.0.0.1:7447"
"""Loopback only: other machines need an explicit --listen (e.g. tcp/0.0.0.0:7447)."""


def listen_endpoints(conf: zenoh.Config) -> list[str] | None:
    """The endpoints a config sets explicitly, or None if it keeps zenoh's default."""
    if conf.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints"):
        return None  # zenoh's own default for routers is every interface (tcp/[::]:7447)
    raw = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(raw, dict):  # per-mode form {router: [...], peer: [...]}
        raw = raw.get("router", [])
    return [str(e) for e in raw]


def router_config(args: argparse.Namespace) -> tuple[zenoh.Config, list[str]]:
    """The router's zenoh config and its listen endpoints (loopback unless told otherwise)."""
    if not args.mode:
        args.mode = "router"
    conf = zenoh_config_from_args(args)
    endpoints = listen_endpoints(conf)
    if endpoints is None:
        endpoints = [DEFAULT_LISTEN]
        conf.insert_json5("listen/endpoints", json.dumps(endpoints))
    return conf, endpoints


def main(args: argparse.Namespace) -> int:
    """Route until SIGINT or SIGTERM."""
    conf, endpoints = router_config(args)
    shutdown = Shutdown("router").install()
    with open_session(conf, "router"):
        shutdown.opened()
        log.info("zenoh router listening on %s", ", ".join(endpoints))
        if endpoints == [DEFAULT_LISTEN]:
            log.info("loopback only: pass --listen tcp/0.0.0.0:7447 to let other machines in")
        shutdown.event.wait()
    return 0
