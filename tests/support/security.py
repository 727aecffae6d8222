"""The secured bus of deploy/security/: certificates from make-certs.sh, and its clients."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import zenoh

from common import bus
from tests.support.processes import REPO, env_without_nsres

MAKE_CERTS = REPO / "deploy" / "security" / "make-certs.sh"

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
