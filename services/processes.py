"""Starting and stopping nsres processes, one way for ``nsres run``, ``nsres bench`` and tests.

A service runs in a fresh interpreter, ``python -m services.cli COMMAND`` (a forked child
hangs in ``zenoh.open``), as a client of a router on a free loopback port.  Its output is
appended to a log file, or stays on the terminal.  It is stopped with SIGTERM, then SIGKILL
if it does not leave in time, and it stops by itself if this process dies (its lifeline,
``services.signals.watch_lifeline``).  It runs in a session of its own: a terminal's Ctrl-C
(SIGINT to its foreground process group) or hang-up reaches this process only, which stops
its children with one SIGTERM each; sharing the group, each child got the terminal's SIGINT
and then that SIGTERM, a second signal, which ends a service at once (``services.signals``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from common.bus import open_router
from services.signals import LIFELINE_ENV


def free_port() -> int:
    """An unused TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int | None = None) -> str:
    """``tcp/127.0.0.1:PORT``, on a free port unless one is given."""
    return f"tcp/127.0.0.1:{port or free_port()}"


@contextlib.contextmanager
def router(*more: str) -> Iterator[str]:
    """A zenoh router in this process on a free loopback port (and on ``more`` endpoints);
    yields the loopback endpoint.  BusError if it cannot listen (e.g. a port in use)."""
    endpoint = loopback_endpoint()
    with open_router([endpoint, *more]):
        yield endpoint


def cli_argv(command: str, *args: str, connect: str | None = None) -> list[str]:
    """``python -P -m services.cli COMMAND ARGS``; with ``connect``, as a client of that
    endpoint. ``-P`` keeps the working directory off ``sys.path``: a service started inside
    a clone runs the installed nsres, not the clone's files."""
    client = ["--mode", "client", "--connect", connect] if connect else []
    return [sys.executable, "-P", "-m", "services.cli", command, *client, *args]


_LIFELINE: tuple[int, int] | None = None
"""This process's lifeline pipe (read end, write end): children hold the read end only."""


def lifeline() -> int:
    """The read end of this process's lifeline, made once; the write end is never written
    and never inherited, so it closes only when this process ends."""
    global _LIFELINE
    if _LIFELINE is None:
        _LIFELINE = os.pipe()
    return _LIFELINE[0]


def spawn(
    argv: Sequence[str],
    log_file: Path | None = None,
    *,
    err_file: Path | None = None,
    env: Mapping[str, str] | None = None,
    nice: int = 0,
    keep_fds: Mapping[str, int] | None = None,
) -> subprocess.Popen:
    """Start ``argv`` with its output appended to ``log_file`` (stderr to ``err_file`` if
    given), or on the terminal without a log file; ``nice`` lowers its priority;
    ``keep_fds`` hands descriptors on, each named by an environment variable of the child.

    A logged child reads nothing (stdin is /dev/null) and writes unbuffered, so its log
    always shows what it has done so far. Every child starts a session of its own (see the
    module docstring); its lifeline still ends it with this process.
    """
    argv = [*(["nice", "-n", str(nice)] if nice else []), *argv]
    fd = lifeline()
    handed = {LIFELINE_ENV: fd, **(keep_fds or {})}
    child_env = dict(os.environ if env is None else env, **{k: str(v) for k, v in handed.items()})
    fds = tuple(handed.values())
    if log_file is None:
        return subprocess.Popen(argv, env=child_env, pass_fds=fds, start_new_session=True)
    child_env["PYTHONUNBUFFERED"] = "1"
    with contextlib.ExitStack() as files:  # the child keeps its own copies of the descriptors
        out = files.enter_context(open(log_file, "ab"))
        err = files.enter_context(open(err_file, "ab")) if err_file else subprocess.STDOUT
        return subprocess.Popen(
            argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=child_env, pass_fds=fds,
            start_new_session=True,
        )  # fmt: skip


def stop(procs: Sequence[subprocess.Popen], timeout: float = 15.0) -> None:
    """SIGTERM every child still running, then SIGKILL the ones that do not leave in time."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
