"""``nsres router``'s config: loopback unless told otherwise, and router mode always, even
as a host router (``--connect CENTRAL``) given the client mode meant for its workers."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from common import bus
from common.bus import connect_endpoints
from services.cli import build_parser
from services.router.main import DEFAULT_LISTEN, router_config

LOCAL = "tcp/127.0.0.1:7447"
"""Where a host router listens for the workers of its host."""


def _router_args(*argv: str) -> argparse.Namespace:
    """Parsed `nsres router` options."""
    parser = argparse.ArgumentParser()
    bus.add_zenoh_args(parser)
    return parser.parse_args(list(argv))


def test_the_router_listens_on_loopback_unless_told_otherwise(tmp_path: Path) -> None:
    assert router_config(_router_args())[1] == ["tcp/127.0.0.1:7447"]
    told = router_config(_router_args("--listen", "tcp/0.0.0.0:7447"))
    assert told[1] == ["tcp/0.0.0.0:7447"]
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "router" }')  # zenoh's own default would be every interface
    conf, endpoints = router_config(_router_args("--zenoh-config", str(bare)))
    assert endpoints == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    assert router_config(_router_args("--zenoh-config", str(own)))[1] == ["tcp/127.0.0.1:7999"]


@pytest.mark.usefixtures("no_nsres_environment")
def test_a_host_router_listens_on_loopback_for_its_workers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``nsres router --connect CENTRAL`` joins CENTRAL and listens on loopback only, in
    router mode even with the NSRES_MODE=client meant for the workers of its host."""
    monkeypatch.setenv("NSRES_MODE", "client")
    args = build_parser("router").parse_args(["router", "--connect", "tcp/10.0.0.1:7447"])
    conf, endpoints = router_config(args)
    assert endpoints == [DEFAULT_LISTEN] == [LOCAL]
    assert json.loads(conf.get_json("listen/endpoints")) == [LOCAL]
    assert connect_endpoints(conf) == ["tcp/10.0.0.1:7447"]
    assert json.loads(conf.get_json("mode")) == "router"
