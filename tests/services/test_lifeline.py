"""The children of ``nsres run`` die with it, even when it is killed with SIGKILL."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import CARTPOLE

pytestmark = pytest.mark.process


def children(pid: int) -> set[int]:
    """The pids whose parent is pid (from /proc)."""
    out = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.add(int(entry.name))
    return out


def alive(pid: int) -> bool:
    """Whether pid still runs (a zombie does not)."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_killed_launcher_takes_its_children_with_it(tmp_path: Path) -> None:
    sets = [f"--set={k}={v}" for k, v in {**CARTPOLE, "run.generations": 10_000}.items()]
    sets = [s.replace("[8]", "8") for s in sets]
    launcher = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", "--workers", "2", "--run-id", "orphans",
         "--out-dir", str(tmp_path), *sets],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while len(kids := children(launcher.pid)) < 4:  # archive, master, two workers
            assert launcher.poll() is None and time.monotonic() < deadline, "run did not start"
            time.sleep(0.2)
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait()
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in kids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in kids if alive(pid)], "children outlived their launcher"
    finally:
        for pid in children(launcher.pid) | {launcher.pid}:
            with contextlib.suppress(OSError):
                os.killpg(pid, signal.SIGKILL)
