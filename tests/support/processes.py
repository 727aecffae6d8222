"""The processes one test starts: each logs stdout and stderr to ``<logs>/<name>.log``.

Every nsres service runs as its own OS process (``python -m services.cli ...``), started and
stopped by :mod:`services.processes` as ``nsres run`` starts them; a test waits for log
lines or exits with bounded timeouts, and :meth:`ProcessGroup.stop_all` stops whatever it
started.  :class:`tests.support.cluster.Cluster` is a group with a router and a run.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

from common.storage.noisefile import CACHE_ENV
from services.processes import cli_argv, spawn, stop
from tests.support.waiting import wait_for

REPO = Path(__file__).resolve().parents[2]
"""The repository's root."""


def nsres(command: str, *args: str) -> list[str]:
    """argv of one nsres command run by this interpreter."""
    return cli_argv(command, *args)


def env_without_nsres() -> dict[str, str]:
    """This environment minus NSRES_* variables, so a developer's settings do not leak in,
    but for the test session's noise table folder (tests/conftest.py sets it)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("NSRES_") or k == CACHE_ENV}


class ProcessGroup:
    """Processes started by one test, each logging stdout+stderr to ``<logs>/<name>.log``."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(
        self,
        name: str,
        argv: Sequence[str],
        *,
        stderr_apart: bool = False,
        env: Mapping[str, str] | None = None,
    ) -> subprocess.Popen:
        """Start ``argv`` (in ``env``, by default this one without NSRES_* variables); with
        ``stderr_apart`` its stderr goes to ``<name>.err``."""
        err = self.logs / f"{name}.err" if stderr_apart else None
        log = self.logs / f"{name}.log"
        env = env_without_nsres() if env is None else env
        self.procs[name] = spawn(argv, log, err_file=err, env=env)
        return self.procs[name]

    def log(self, name: str, suffix: str = "log") -> str:
        """What a process has written so far (``suffix`` "err": its separate stderr)."""
        path = self.logs / f"{name}.{suffix}"
        return path.read_text(errors="replace") if path.exists() else ""

    def tails(self, lines: int = 15) -> str:
        """The last lines of every log, for failure messages."""
        parts = []
        for path in sorted(self.logs.glob("*.log")) + sorted(self.logs.glob("*.err")):
            tail = path.read_text(errors="replace").splitlines()[-lines:]
            parts.append(f"--- {path.name}\n" + "\n".join(tail))
        return "\n".join(parts)

    def wait_log(
        self, name: str, pattern: str, timeout: float = 60.0, suffix: str = "log"
    ) -> re.Match[str]:
        """Wait until the log of ``name`` matches ``pattern``; fail at once if it exits first."""

        def found() -> re.Match[str] | None:
            match = re.search(pattern, self.log(name, suffix))
            if match is None and self.procs[name].poll() is not None:
                raise AssertionError(
                    f"{name} exited ({self.procs[name].returncode}) before logging "
                    f"{pattern!r}\n{self.tails()}"
                )
            return match

        return wait_for(found, timeout, lambda: f"{name} to log {pattern!r}\n{self.tails()}")

    def wait_exit(self, name: str, timeout: float = 180.0) -> int:
        """Wait for ``name`` to exit; its return code (fail with the logs if it does not)."""
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{name} still running after {timeout:g} s\n{self.tails()}"
            ) from None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Signal a process (SIGKILL by default) and reap it."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
        proc.wait(30)

    def stop(self, name: str, timeout: float = 10.0) -> int:
        """SIGTERM one process, SIGKILL it if it does not leave in time; its return code."""
        stop([self.procs[name]], timeout)
        return self.procs[name].returncode

    def stop_all(self) -> None:
        """Stop every process this group started, last started first."""
        for name in reversed(list(self.procs)):
            self.stop(name)
