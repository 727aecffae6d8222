"""Where others attach to a run: the address nsres run prints, and its options."""

from __future__ import annotations

import socket

import pytest

from common.config import load_config
from common.storage.runfiles import RunFiles
from services import launcher


def test_without_a_route_the_attach_address_is_an_interfaces_not_the_host_name(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A host name can resolve to 127.0.0.1 on other machines (Debian's /etc/hosts does).
    def no_route(self: socket.socket, address: object) -> None:
        raise OSError("Network is unreachable")

    monkeypatch.setattr(socket.socket, "connect", no_route)
    monkeypatch.setattr(launcher, "interface_addresses", lambda: ["10.1.2.3"])
    assert launcher.attach_endpoint("tcp/0.0.0.0:7447") == "tcp/10.1.2.3:7447"
    monkeypatch.setattr(launcher, "interface_addresses", lambda: [])
    assert launcher.this_host() == socket.gethostname()  # the last resort


@pytest.mark.parametrize("progress", [True, False])
def test_no_progress_reaches_the_master(tmp_path, monkeypatch, progress: bool) -> None:
    started: list[list[str]] = []
    monkeypatch.setattr(launcher, "spawn", lambda argv, log_file, **_: started.append(argv))
    config = load_config("quickstart", {"run.run_id": "r", "run.out_dir": str(tmp_path)})
    plan = launcher.RunPlan(config, RunFiles(tmp_path / "r"), 1, [], "plain", "info",
                            progress=progress)  # fmt: skip
    plan.master("tcp/127.0.0.1:1", resume=False)
    assert ("--no-progress" in started[0]) is not progress
