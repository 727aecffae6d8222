"""``nsres run``: an in-process zenoh router on loopback, then archive, master and workers
as separate processes (spawned as fresh interpreters: a forked child hangs in zenoh.open).

The master inherits the terminal (progress bar and one line per generation); archive and
workers log to ``runs/<run-id>/logs/``. When the master finishes, everything else is
stopped with SIGTERM; Ctrl-C stops everything.
"""

from __future__ import annotations

import logging
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from common.config import Config
from common.runfiles import RunFiles

log = logging.getLogger("nsres.run")


def free_port() -> int:
    """An unused TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def router_config(endpoint: str) -> zenoh.Config:
    """Router mode on one loopback endpoint, multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _service(
    command: str,
    endpoint: str,
    extra: list[str],
    log_file: Path | None,
    log_format: str,
    log_level: str,
) -> subprocess.Popen:
    """Start `python -m services.cli COMMAND` connected as a client to endpoint."""
    argv = [
        sys.executable,
        "-m",
        "services.cli",
        command,
        "--mode",
        "client",
        "--connect",
        endpoint,
        "--log-format",
        log_format,
        "--log-level",
        log_level,
        *extra,
    ]
    out = open(log_file, "ab") if log_file else None  # noqa: SIM115 - owned by the child
    return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT if out else None)


def _stop(procs: list[subprocess.Popen], timeout: float = 15.0) -> None:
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


def launch(
    config: Config,
    workers: int,
    resume: bool = False,
    log_format: str = "plain",
    log_level: str = "info",
) -> int:
    """Run one experiment on this machine; returns the master's exit code."""
    from services.master.main import check_run_folder

    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    if resume and files.config_path.exists():
        config = files.load_config()
    check_run_folder(config, resume)
    files.create(config)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(router_config(endpoint)):
        log.info(
            "run %s: router %s, %d workers, logs in %s",
            config.run.run_id,
            endpoint,
            workers,
            files.logs,
        )
        run = ["--run", config.run.run_id]
        archive = _service(
            "archive",
            endpoint,
            [*run, "--data-dir", config.run.out_dir],
            files.logs / "archive.log",
            log_format,
            log_level,
        )
        pool = [
            _service(
                "worker",
                endpoint,
                [*run, "--worker-id", f"local-{i}"],
                files.logs / f"worker-{i}.log",
                log_format,
                log_level,
            )
            for i in range(workers)
        ]
        master_args = ["--config", str(files.config_path)] + (["--resume"] if resume else [])
        master = _service("master", endpoint, master_args, None, log_format, log_level)
        try:
            code = master.wait()
        except KeyboardInterrupt:
            log.info(
                "interrupted: stopping the run (resume with --resume --run-id %s)",
                config.run.run_id,
            )
            code = 130
        finally:
            _stop([master, *pool, archive])
    if code == 0:
        log.info("run %s finished: %s", config.run.run_id, files.root)
    return code
