"""What the bus tests share: zenoh configs built as the commands build them, two linked
peer sessions, and a run id per test."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest
import zenoh

from common import bus, wire
from services.processes import free_port


def config(*argv: str) -> zenoh.Config:
    """A zenoh config built the way every nsres command builds it."""
    parser = argparse.ArgumentParser()
    bus.add_zenoh_args(parser)
    return bus.zenoh_config_from_args(parser.parse_args(list(argv)))


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(listener, connector) peer sessions linked over loopback TCP."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = bus.open_session(config("--listen", endpoint), "a")
    b = bus.open_session(config("--connect", endpoint), "b")
    yield a, b
    b.close()
    a.close()


@pytest.fixture
def run(request: pytest.FixtureRequest) -> str:
    """A run id unique to the test."""
    return wire.safe_id(request.node.name)[:64].replace(".", "-")
