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


@contextlib.contextmanager
def loopback_router() -> Iterator[str]:
    """A zenoh router in this process (threads, no process) on a free loopback port; yields
    its endpoint.

    It is the router :func:`services.processes.router` opens (``bus.zenoh_config`` in router
    mode, multicast scouting off), but it does not wait zenoh's scouting delay (500 ms)
    before it serves: on loopback there is nothing to scout for, and the fast tier opens one
    for many tests.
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
    """(listener, connector): two peer sessions linked over loopback TCP, both closed on
    the way out whatever happened."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with contextlib.ExitStack() as opened:
        a = opened.enter_context(bus.open_session(config("--listen", endpoint), "a"))
        b = opened.enter_context(bus.open_session(config("--connect", endpoint), "b"))
        yield a, b
