"""Zenoh configs and sessions as the commands build them: real sessions on loopback, with
multicast scouting off, as in zenoh-python's own tests."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator

import zenoh

from common import bus
from services.processes import free_port


def config(*argv: str) -> zenoh.Config:
    """A zenoh config built the way every nsres command builds it from ``argv``."""
    parser = argparse.ArgumentParser()
    bus.add_zenoh_args(parser)
    return bus.zenoh_config_from_args(parser.parse_args(list(argv)))


NO_SCOUTING_WAIT = ("--cfg", "scouting/delay:0")
"""Zenoh waits its scouting delay (500 ms) in some session opens, for peers to scout; on
loopback with multicast off there are none, and the fast tier opens many sessions."""


@contextlib.contextmanager
def loopback_router() -> Iterator[str]:
    """A zenoh router in this process (threads, no process) on a free loopback port; yields
    its endpoint.

    It is the router :func:`services.processes.router` opens (``bus.zenoh_config`` in router
    mode, multicast scouting off) without zenoh's scouting wait (:data:`NO_SCOUTING_WAIT`).
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = bus.zenoh_config("router", listen=[endpoint], settings={"scouting/delay": 0})
    with zenoh.open(conf):
        yield endpoint


def client_session(endpoint: str) -> zenoh.Session:
    """A client session of this test on the router at ``endpoint``."""
    return bus.open_session(bus.zenoh_config("client", [endpoint]), "test")


@contextlib.contextmanager
def linked_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(listener, connector): two peer sessions linked over loopback TCP, as the commands
    build them (without the scouting wait), both closed on the way out whatever happened."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with contextlib.ExitStack() as opened:
        listen = config("--listen", endpoint, *NO_SCOUTING_WAIT)
        connect = config("--connect", endpoint, *NO_SCOUTING_WAIT)
        a = opened.enter_context(bus.open_session(listen, "a"))
        b = opened.enter_context(bus.open_session(connect, "b"))
        yield a, b
