"""A peer session that is told nowhere to listen listens on loopback only, as the router
does; --listen and a config file still decide where it listens when they say so."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import zenoh

from common import bus


def args(*argv: str) -> argparse.Namespace:
    """The zenoh options of a command, parsed from argv."""
    parser = argparse.ArgumentParser()
    bus.add_zenoh_args(parser)
    return parser.parse_args(list(argv))


def listening_addresses() -> set[str]:
    """The local addresses this process's TCP sockets listen on (from /proc)."""
    inodes = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                found.add(cols[1].rsplit(":", 1)[0])
    return found


LOOPBACK = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1 and ::1, as /proc writes


def test_a_peer_listens_on_loopback_unless_told(tmp_path: Path) -> None:
    conf = bus.zenoh_config_from_args(args())
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    told = bus.zenoh_config_from_args(args("--listen", "tcp/0.0.0.0:0"))
    assert json.loads(told.get_json("listen/endpoints")) == ["tcp/0.0.0.0:0"]
    own = tmp_path / "own.json5"
    own.write_text('{listen: {endpoints: ["tcp/127.0.0.2:0"]}}')
    from_file = bus.zenoh_config_from_args(args("--zenoh-config", str(own)))
    assert json.loads(from_file.get_json("listen/endpoints")) == ["tcp/127.0.0.2:0"]
    client = bus.zenoh_config_from_args(args("--mode", "client", "--connect", "tcp/127.0.0.1:1"))
    assert bus.listen_endpoints(client) is None  # clients listen nowhere by default
    before = listening_addresses()
    with zenoh.open(conf):
        opened = listening_addresses() - before
    assert opened and opened <= LOOPBACK, opened
