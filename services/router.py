"""``nsres router``: a zenoh session in router mode, so no external zenohd is needed."""

from __future__ import annotations

import argparse
import logging

from common.bus import open_session, zenoh_config_from_args
from services.signals import Shutdown

log = logging.getLogger("nsres.router")

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def main(args: argparse.Namespace) -> int:
    """Route until SIGINT or SIGTERM."""
    if not args.mode:
        args.mode = "router"
    if not args.listen and not args.zenoh_config:
        args.listen = [DEFAULT_LISTEN]  # a config file's own listen endpoints take precedence
    shutdown = Shutdown("router").install()
    with open_session(zenoh_config_from_args(args), "router"):
        shutdown.opened()
        log.info("zenoh router listening on %s", ", ".join(args.listen or ["(config file)"]))
        shutdown.event.wait()
    return 0
