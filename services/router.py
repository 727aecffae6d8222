"""``nsres router``: a zenoh session in router mode, so no external zenohd is needed."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from common.bus import open_session, zenoh_config_from_args

log = logging.getLogger("nsres.router")


def main(args: argparse.Namespace) -> int:
    """Route until SIGINT or SIGTERM."""
    if not args.mode:
        args.mode = "router"
    if not args.listen:
        args.listen = ["tcp/0.0.0.0:7447"]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(zenoh_config_from_args(args), "router"):
        log.info("zenoh router listening on %s", ", ".join(args.listen))
        stop.wait()
    return 0
