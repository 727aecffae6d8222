"""``nsres health``: the container healthcheck against a real router on loopback."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest
import zenoh

from common import wire
from services.cli import build_parser
from services.inspection.health import check, main
from services.processes import free_port
from tests.support.bus import client_session


@pytest.fixture
def router(router_endpoint: str) -> Iterator[tuple[str, zenoh.Session]]:
    """(endpoint, a client session) of a router in this process, listening on loopback."""
    with client_session(router_endpoint) as session:
        yield router_endpoint, session


def health(endpoint: str, *argv: str) -> tuple[bool, str]:
    """check() with the arguments `nsres health` would parse."""
    args = build_parser().parse_args(["health", "--connect", endpoint, "--timeout", "2", *argv])
    return check(args)


def test_router_unreachable_is_unhealthy() -> None:
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    healthy, reason = health(nowhere, "--role", "router", "--timeout", "0.5")  # the last wins
    assert not healthy and "unreachable" in reason


def test_router_reachable_is_healthy(router: tuple[str, zenoh.Session]) -> None:
    assert health(router[0], "--role", "router")[0]


def test_module_entry_point_exit_status(
    router: tuple[str, zenoh.Session], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--connect", router[0], "--role", "router"]) == 0
    assert main(["--connect", router[0], "--role", "master", "--timeout", "1"]) == 1
    assert capsys.readouterr().out.splitlines()[-1].startswith("unhealthy: master:")


@pytest.mark.parametrize("asked", ["r1", ""])  # "": compose's NSRES_RUN= for any run
def test_idle_worker_is_healthy_until_a_master_appears(
    router: tuple[str, zenoh.Session], asked: str
) -> None:
    endpoint, session = router
    assert health(endpoint, "--role", "worker", "--run", asked)[0]
    assert health(endpoint, "--role", "archive", "--run", "")[0]
    assert not health(endpoint, "--role", "master", "--run-id", asked)[0]
    master = session.liveliness().declare_token(wire.alive_key("r1", "master", "m"))
    try:
        assert health(endpoint, "--role", "master", "--run-id", asked)[0]
        healthy, reason = health(endpoint, "--role", "worker", "--run", asked)
        assert not healthy and "r1" in reason
        worker = session.liveliness().declare_token(
            wire.alive_key("r1", "worker", f"{socket.gethostname()}-1-abcd")
        )
        assert health(endpoint, "--role", "worker", "--run", asked)[0]
        assert not health(endpoint, "--role", "worker", "--worker-id", "someone-else")[0]
        worker.undeclare()
    finally:
        master.undeclare()


def test_archive_follows_the_runs_of_live_masters(router: tuple[str, zenoh.Session]) -> None:
    endpoint, session = router
    assert health(endpoint, "--role", "archive")[0]
    assert not health(endpoint, "--role", "archive", "--run", "r2")[0]
    master = session.liveliness().declare_token(wire.alive_key("r2", "master", "m"))
    archive = None
    try:
        assert not health(endpoint, "--role", "archive")[0]
        archive = session.liveliness().declare_token(wire.alive_key("r2", "archive", "a"))
        assert health(endpoint, "--role", "archive")[0]
        assert health(endpoint, "--role", "archive", "--run", "r2")[0]
    finally:
        master.undeclare()
        if archive is not None:
            archive.undeclare()


def test_a_bad_run_id_is_one_line_not_a_traceback(router: tuple[str, zenoh.Session]) -> None:
    healthy, reason = health(router[0], "--role", "worker", "--run", "no/such")
    assert not healthy and reason.startswith("--run: 'no/such' is not a valid run id")
