"""Helpers of the spy/status, security and network-namespace tests: processes, waits, certs.

Every nsres service runs as its own OS process (``python -m services.cli ...``), logging
to a file (started and stopped by :mod:`services.processes`); tests wait for log lines,
files or exits with bounded timeouts, never sleeps used as synchronisation.  :class:`Procs`
kills whatever it started.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from common import bus
from services.processes import cli_argv, spawn, stop

REPO = Path(__file__).resolve().parents[2]
MAKE_CERTS = REPO / "deploy" / "security" / "make-certs.sh"

CARTPOLE = [
    "--set", "env.id=CartPole-v1",
    "--set", "strategy.population=10",
    "--set", "strategy.noise_table_size=100000",
    "--set", "run.generations=2",
]  # fmt: skip
"""Master overrides of a run that takes a few seconds."""


def tiny_sweep(name: str, novelty: str) -> list[str]:
    """``nsres sweep`` options of 2 seeds × ``novelty`` (e.g. "knn,lid") of a tiny CartPole
    config, 3 generations each: runs ``<name>-<kind>-k10-s<seed>``, summary
    ``<name>-sweep.csv``."""
    return [
        "--preset", "quickstart",
        "--set", "env.id=CartPole-v1",
        "--set", "strategy.population=10",
        "--set", "strategy.noise_table_size=100000",
        "--generations", "3",
        "--seeds", "0,1",
        "--novelty", novelty,
        "--name", name,
    ]  # fmt: skip


T = TypeVar("T")


def wait_for(predicate: Callable[[], T], timeout: float, what: str | Callable[[], str]) -> T:
    """Poll ``predicate`` until it returns something truthy; fail naming what was awaited."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            detail = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout:g} s waiting for {detail}")
        time.sleep(0.05)


def nsres(command: str, *args: str) -> list[str]:
    """argv of one nsres command run by this interpreter."""
    return cli_argv(command, *args)


class Procs:
    """Processes started by one test, each logging stdout+stderr to ``<logs>/<name>.log``."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: Sequence[str], stderr_apart: bool = False) -> subprocess.Popen:
        """Start ``argv``; with ``stderr_apart`` stderr goes to ``<name>.err``."""
        err = self.logs / f"{name}.err" if stderr_apart else None
        log = self.logs / f"{name}.log"
        self.procs[name] = spawn(argv, log, err_file=err, env=env_without_nsres())
        return self.procs[name]

    def text(self, name: str, suffix: str = "log") -> str:
        """What a process has written so far."""
        path = self.logs / f"{name}.{suffix}"
        return path.read_text(errors="replace") if path.exists() else ""

    def tails(self, lines: int = 15) -> str:
        """The last lines of every log, for failure messages."""
        parts = []
        for path in sorted(self.logs.glob("*.log")) + sorted(self.logs.glob("*.err")):
            tail = path.read_text(errors="replace").splitlines()[-lines:]
            parts.append(f"--- {path.name}\n" + "\n".join(tail))
        return "\n".join(parts)

    def wait_log(self, name: str, pattern: str, timeout: float, suffix: str = "log") -> str:
        """Wait until the log of ``name`` matches ``pattern``; returns the match."""

        def found() -> str | None:
            match = re.search(pattern, self.text(name, suffix))
            if match is None and self.procs[name].poll() is not None:
                raise AssertionError(
                    f"{name} exited ({self.procs[name].returncode}) before logging "
                    f"{pattern!r}\n{self.tails()}"
                )
            return match.group(0) if match else None

        return wait_for(found, timeout, lambda: f"{name} to log {pattern!r}\n{self.tails()}")

    def wait_exit(self, name: str, timeout: float) -> int:
        """Wait for ``name`` to exit; its return code."""
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{name} still running after {timeout:g} s\n{self.tails()}"
            ) from None

    def stop(self, name: str, timeout: float = 10.0) -> int:
        """SIGTERM one process, SIGKILL it if it does not leave in time."""
        stop([self.procs[name]], timeout)
        return self.procs[name].returncode

    def stop_all(self) -> None:
        """Stop every process this object started (last started first)."""
        for name in reversed(list(self.procs)):
            self.stop(name)


WORKER_LOGINS = 4
"""Worker logins (worker-1 ... worker-4) the tests' make-certs.sh runs make."""


def make_certs(out: Path, *names: str) -> Path:
    """Run deploy/security/make-certs.sh into ``out``; fail clearly without openssl."""
    env = dict(env_without_nsres(), NSRES_WORKER_LOGINS=str(WORKER_LOGINS))
    done = subprocess.run(
        ["bash", str(MAKE_CERTS), str(out), *names],
        capture_output=True, text=True, check=False, env=env,
    )  # fmt: skip
    assert done.returncode == 0, f"make-certs.sh failed ({done.returncode}):\n{done.stderr}"
    return out


def client_config(path: Path, endpoint: str, **settings: Any) -> zenoh.Config:
    """A client config from ``path``, connecting to ``endpoint``, plus ``a/b=value`` settings.

    Keyword names use ``__`` for ``/``: ``transport__auth__usrpwd__password="x"``.
    """
    settings = {key.replace("__", "/"): value for key, value in settings.items()}
    return bus.zenoh_config("client", [endpoint], base=path, settings=settings)


def open_client(
    path: Path, endpoint: str, timeout_ms: int = 10_000, **settings: Any
) -> zenoh.Session:
    """Open a client session; NoRouterError if the router refuses it within the timeout."""
    conf = client_config(
        path, endpoint, connect__timeout_ms=timeout_ms, connect__exit_on_failure=True, **settings
    )
    return bus.open_session(conf, "test")


def env_without_nsres() -> dict[str, str]:
    """This environment minus NSRES_* variables, so a developer's settings do not leak in."""
    return {k: v for k, v in os.environ.items() if not k.startswith("NSRES_")}
