"""``nsres run``: an in-process zenoh router, then archive, master and workers as separate
processes (spawned as fresh interpreters: a forked child hangs in zenoh.open), supervised.

The router always listens on a private loopback port, which the children connect to;
``--listen`` adds endpoints for others (``nsres status``, ``nsres spy``, extra workers).
The master inherits the terminal (progress bar and one line per generation); archive and
workers log to ``runs/<run-id>/logs/``.

Supervision, as compose's restart policies: an archive that exits, or a worker that fails,
is started again with a log line; one that dies ``RESTART_LIMIT`` times within
``RESTART_WINDOW_S`` ends the run with one error line.  A master that dies ends the run
with its exit code and the ``--resume`` command that continues it.  When the master
finishes, everything else is stopped with SIGTERM; Ctrl-C or SIGTERM stops everything.
"""

from __future__ import annotations

import contextlib
import logging
import re
import shlex
import signal
import socket
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Final

from common.bus import ZenohArgsError, check_endpoint
from common.config import Config
from common.storage.runfiles import RunFiles
from common.storage.runlock import RUN_LOCK_ENV, run_lock
from services.args import source as source_of
from services.processes import cli_argv, router, spawn, stop

log = logging.getLogger("nsres.run")

RESTART_LIMIT: Final = 3
"""Deaths of one child within RESTART_WINDOW_S that end the run instead of a restart."""

RESTART_WINDOW_S: Final = 60.0
"""The window, in seconds, of the give-up rule."""

POLL_S: Final = 0.1
"""Seconds between two looks at the children."""

_WILDCARD_HOSTS: Final = frozenset({"0.0.0.0", "[::]", "::"})


class GiveUp(RuntimeError):
    """A child keeps dying: the run ends instead of restarting it again."""


# ---------------------------------------------------------------------------- the router


def check_listen(endpoints: list[str]) -> list[str]:
    """Valid ``--listen`` endpoints with a fixed port (one can attach to them), else raise
    naming the flag, or NSRES_LISTEN when they are its value."""
    source = source_of("--listen", ",".join(endpoints))
    checked = [check_endpoint(e, source, listen=True) for e in endpoints if e.strip()]
    for endpoint in checked:
        if re.search(r":0(?:[?#].*)?$", endpoint):
            raise ZenohArgsError(
                f"{source} {endpoint!r}: nsres run needs a fixed port to say where to "
                "attach, e.g. tcp/0.0.0.0:7447"
            )
    return checked


def this_host() -> str:
    """This machine's address as others would reach it: the outgoing interface's, else the
    first non-loopback address of an interface, else the host name (which may resolve to
    127.0.0.1 elsewhere, as Debian's /etc/hosts makes it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))  # UDP: picks the outgoing interface, sends nothing
            return s.getsockname()[0]
        except OSError:
            pass
    return next(iter(interface_addresses()), socket.gethostname())


def interface_addresses() -> list[str]:
    """The IPv4 addresses of this machine's interfaces, loopback left out (Linux)."""
    import fcntl
    import struct

    found = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))
            except OSError:  # no IPv4 address on this interface (SIOCGIFADDR failed)
                continue
            address = socket.inet_ntoa(packed[20:24])
            if not address.startswith("127."):
                found.append(address)
    return found


def _host(endpoint: str) -> str:
    """The host part of PROTO/HOST:PORT (empty for other endpoints)."""
    addr = re.split(r"[?#]", endpoint.partition("/")[2], maxsplit=1)[0]
    return addr.rpartition(":")[0]


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint is reachable from this machine only."""
    if endpoint.partition("/")[0] in ("unixsock-stream", "unixpipe"):
        return True
    host = _host(endpoint).strip("[]")
    return host == "localhost" or host.startswith("127.") or host == "::1"


def attach_endpoint(listen: str) -> str:
    """The endpoint to --connect to for a listen endpoint (a wildcard host becomes ours)."""
    proto, _, rest = listen.partition("/")
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, sep, port = addr.rpartition(":")
    if not sep or host not in _WILDCARD_HOSTS:
        return f"{proto}/{addr}"
    return f"{proto}/{this_host()}:{port}"


# ---------------------------------------------------------------------------- children


def describe_exit(code: int) -> str:
    """'exit code 3' or 'killed by SIGKILL'."""
    if code >= 0:
        return f"exit code {code}"
    with contextlib.suppress(ValueError):
        return f"killed by {signal.Signals(-code).name}"
    return f"killed by signal {-code}"


def shell_code(code: int) -> int:
    """A Popen return code as a shell reports it: 128 + N for death by signal N."""
    return 128 - code if code < 0 else code


@dataclass
class Child:
    """One supervised service: how to start it (given its restart count) and its history."""

    name: str
    start: Callable[[int], subprocess.Popen]
    restart_after_exit_0: bool
    """True for a service that never leaves by itself (the archive); workers leave with 0."""
    log_file: Path | None = None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    deaths: deque[float] = field(default_factory=deque)
    finished: bool = False

    def launch(self) -> None:
        """Start (or start again) the process."""
        self.proc = self.start(self.restarts)


class Supervisor:
    """Restarts children that die, and gives up on one that dies too often."""

    def __init__(
        self,
        children: list[Child],
        limit: int = RESTART_LIMIT,
        window: float = RESTART_WINDOW_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.children, self.limit, self.window, self.clock = children, limit, window, clock

    def start(self) -> None:
        """Start every child."""
        for child in self.children:
            child.launch()

    def check(self) -> None:
        """Handle every child that has exited since the last check (GiveUp if one must)."""
        for child in self.children:
            code = None if child.finished or child.proc is None else child.proc.poll()
            if code is not None:
                self._exited(child, code)

    def _exited(self, child: Child, code: int) -> None:
        """Restart a child that died, or mark one that left as finished."""
        if code == 0 and not child.restart_after_exit_0:
            child.finished = True
            log.debug("%s left (exit code 0)", child.name)
            return
        now = self.clock()
        child.deaths.append(now)
        while child.deaths and child.deaths[0] < now - self.window:
            child.deaths.popleft()
        if len(child.deaths) >= self.limit:
            where = f"; see {child.log_file}" if child.log_file else ""
            raise GiveUp(
                f"{child.name} died {len(child.deaths)} times within {self.window:g} s "
                f"(last: {describe_exit(code)}); giving up{where}"
            )
        child.restarts += 1
        log.warning(
            "%s died (%s); restarting it (death %d within %g s; the run gives up at %d)",
            child.name,
            describe_exit(code),
            len(child.deaths),
            self.window,
            self.limit,
        )
        child.launch()

    def watch(self, main: subprocess.Popen, cancel: threading.Event | None = None) -> int:
        """Supervise until main exits; return its exit code (GiveUp if a child must stop;
        KeyboardInterrupt once ``cancel`` is set, as Ctrl-C would)."""
        while main.poll() is None:
            if cancel is not None and cancel.is_set():
                raise KeyboardInterrupt
            self.check()
            with contextlib.suppress(subprocess.TimeoutExpired):
                main.wait(POLL_S)
        return main.returncode

    def procs(self) -> list[subprocess.Popen]:
        """The current process of every child."""
        return [c.proc for c in self.children if c.proc is not None]


def _interrupt(_signum: int, _frame: FrameType | None) -> None:
    """SIGTERM ends the run as Ctrl-C does."""
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """While inside, SIGTERM raises KeyboardInterrupt (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# ---------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class ExternalBus:
    """A router elsewhere (a lab's) that a run's services join instead of a router of its own."""

    connect: tuple[str, ...]
    """The router's endpoints (``--connect``), e.g. ``("tcp/10.0.0.1:7447",)``."""
    mode: str = "client"
    """The services' zenoh mode."""
    options: tuple[str, ...] = ()
    """More zenoh options for every service, e.g. ``("--zenoh-config", "master.json5")``."""
    archive_options: tuple[str, ...] = ()
    """Options for the archive only, after the others (on a secured bus, its own login)."""

    def argv(self, command: str) -> list[str]:
        """The zenoh options of a service's command line (command: archive, master, ...)."""
        connect = [word for endpoint in self.connect for word in ("--connect", endpoint)]
        own = self.archive_options if command == "archive" else ()
        return ["--mode", self.mode, *connect, *self.options, *own]


@dataclass(frozen=True)
class RunPlan:
    """What one `nsres run` starts, and how to say it again with --resume."""

    config: Config
    files: RunFiles
    workers: int
    listen: list[str]
    log_format: str
    log_level: str
    tensorboard: bool = False
    """The master also writes TensorBoard scalars."""
    archives: int = 1
    """Archive replicas: the unnamed one (data in archive/), then replicas 2, 3, ..."""
    bus: ExternalBus | None = None
    """A router elsewhere that every service joins; None: the run's own, on loopback."""
    resume_hint: str = ""
    """What to say instead of the `nsres run --resume` line (a sweep says to run it again)."""
    progress: bool = True
    """The master shows its progress bar on the terminal."""
    master_log: bool = False
    """The master logs to ``logs/master.log`` instead of the terminal (runs side by side)."""
    cancel: threading.Event | None = None
    """Set from another thread to stop the run as Ctrl-C would (a parallel sweep's)."""
    run_lock: int | None = None
    """The run folder's lock this launcher holds, handed on to its master."""

    def resume_command(self) -> str:
        """The exact `nsres run --resume` line that continues this run (or resume_hint);
        before its first checkpoint, the line that starts it again from its config.toml."""
        if self.resume_hint:
            return self.resume_hint
        if self.files.latest.exists():
            words = ["nsres", "run", "--resume", "--run-id", self.config.run.run_id]
            if self.config.run.out_dir != "runs":
                words += ["--out-dir", self.config.run.out_dir]
        else:
            words = ["nsres", "run", "--config", str(self.files.config_path)]
        words += ["--workers", str(self.workers)]
        if self.archives != 1:
            words += ["--archives", str(self.archives)]
        for endpoint in self.listen:
            words += ["--listen", endpoint]
        if self.tensorboard:
            words.append("--tensorboard")
        return shlex.join(words)

    def children(self, endpoint: str) -> list[Child]:
        """The archive replicas and the workers, each started as a client of endpoint."""
        archives = [self._archive(i, endpoint) for i in range(1, self.archives + 1)]
        return [*archives, *(self._worker(i, endpoint) for i in range(self.workers))]

    def _archive(self, i: int, endpoint: str) -> Child:
        """Archive replica i: the first is unnamed (archive/, archive.log), then i (archive-i/)."""
        name = "" if i == 1 else str(i)
        suffix = f"-{name}" if name else ""
        log_file = self.files.logs / f"archive{suffix}.log"
        args = ["--run", self.config.run.run_id, "--data-dir", self.config.run.out_dir,
                "--keep-alive"]  # this launcher ends it  # fmt: skip
        args += ["--replica", name] if name else []
        return Child(
            f"archive{suffix}",
            lambda _n: spawn(self._argv("archive", endpoint, args), log_file),
            restart_after_exit_0=True,
            log_file=log_file,
        )

    def _worker(self, i: int, endpoint: str) -> Child:
        """Worker i; a restarted one takes a fresh id (local-i-rN) on the bus."""
        log_file = self.files.logs / f"worker-{i}.log"

        def start(restarts: int) -> subprocess.Popen:
            worker_id = f"local-{i}" + (f"-r{restarts}" if restarts else "")
            extra = ["--run", self.config.run.run_id, "--worker-id", worker_id]
            return spawn(self._argv("worker", endpoint, extra), log_file)

        return Child(f"worker {i}", start, restart_after_exit_0=False, log_file=log_file)

    def master(self, endpoint: str, resume: bool) -> subprocess.Popen:
        """The master, on the terminal."""
        extra = ["--config", str(self.files.config_path)] + (["--resume"] if resume else [])
        extra += ["--tensorboard"] if self.tensorboard else []
        extra += [] if self.progress else ["--no-progress"]
        log_file = self.files.logs / "master.log" if self.master_log else None
        lock = {} if self.run_lock is None else {RUN_LOCK_ENV: self.run_lock}
        return spawn(self._argv("master", endpoint, extra), log_file, keep_fds=lock)

    def _argv(self, command: str, endpoint: str, extra: list[str]) -> list[str]:
        logging_options = ["--log-format", self.log_format, "--log-level", self.log_level]
        if self.bus is not None:  # endpoint is the external router's: its options say it all
            return cli_argv(command, *self.bus.argv(command), *logging_options, *extra)
        return cli_argv(command, *logging_options, *extra, connect=endpoint)


def _announce(plan: RunPlan, private: str) -> None:
    """Log the run's router and, in one line, where others can attach."""
    workers = f"{plan.workers} worker{'s' if plan.workers != 1 else ''}"
    log.info(
        "run %s: %s, logs in %s; services on %s",
        plan.config.run.run_id,
        workers,
        plan.files.logs,
        private,
    )
    public = attach_endpoint(plan.listen[0]) if plan.listen else private
    if plan.bus is not None:
        public = plan.bus.connect[0]
    log.info("attach with: nsres status --mode client --connect %s", public)
    for endpoint in plan.listen:
        if not is_loopback(endpoint):
            log.warning(
                "--listen %s: the bus has no authentication; anyone who can reach it can "
                "steer the run (docs/security.md secures it)",
                endpoint,
            )


CONFIG_ERROR = 2
"""A service's exit code for a config it refuses (services.cli.main's for a ConfigError)."""


def _supervise(plan: RunPlan, endpoint: str, resume: bool) -> int:
    """Start the services, supervise them until the master exits; return the run's code."""
    supervisor = Supervisor(plan.children(endpoint))
    supervisor.start()
    master = plan.master(endpoint, resume)
    run_id = plan.config.run.run_id
    try:
        with sigterm_interrupts():
            code = supervisor.watch(master, plan.cancel)
    except KeyboardInterrupt:
        log.info("interrupted: stopping the run; continue with: %s", plan.resume_command())
        return 130
    except GiveUp as err:
        log.error("run %s: %s", run_id, err)
        log.info("continue with: %s", plan.resume_command())
        return 1
    finally:
        stop([master, *supervisor.procs()])
    if code == CONFIG_ERROR:  # it said why in one line; a resume would say it again
        where = f"its log: {plan.files.logs / 'master.log'}" if plan.master_log else "above"
        log.error("run %s: the master refused the config (%s)", run_id, where)
    elif code != 0:
        log.error(
            "run %s: the master died (%s); the run ends with exit code %d",
            run_id,
            describe_exit(code),
            shell_code(code),
        )
        log.info("continue with: %s", plan.resume_command())
    return shell_code(code)


@contextlib.contextmanager
def _bus_of(plan: RunPlan) -> Iterator[str]:
    """A router of the run's own on loopback, or the external one; yields the endpoint."""
    if plan.bus is not None:
        yield plan.bus.connect[0]
        return
    with router(*plan.listen) as private:
        yield private


def launch(
    config: Config,
    workers: int,
    resume: bool = False,
    log_format: str = "plain",
    log_level: str = "info",
    listen: list[str] | None = None,
    tensorboard: bool = False,
    archives: int = 1,
    bus: ExternalBus | None = None,
    resume_hint: str = "",
    progress: bool = True,
    cancel: threading.Event | None = None,
) -> int:
    """Run one experiment on this machine; returns the master's exit code (1 on give-up).

    With ``tensorboard`` the master also writes TensorBoard scalars of every generation;
    ``archives`` > 1 starts that many archive replicas (the first unnamed, then 2, 3, ...).
    With ``bus`` the services join that router, and the run starts no router of its own.
    With ``cancel`` (a run among others, in a thread of its own) the master logs to
    ``logs/master.log`` and setting it stops the run as Ctrl-C would (exit code 130).
    """
    from services.master.runfolder import check_run_folder

    endpoints = check_listen(listen or [])
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    with run_lock(files.root, config.run.run_id) as lock:
        check_run_folder(config, resume)
        if resume:  # a damaged metrics.csv is named now, not by the master once all is up
            files.read_metrics()
        files.create(config, resume)  # the master says when the code differs
        plan = RunPlan(config, files, workers, endpoints, log_format, log_level, tensorboard,
                       archives, bus=bus, resume_hint=resume_hint, progress=progress,
                       master_log=cancel is not None, cancel=cancel, run_lock=lock)  # fmt: skip
        with _bus_of(plan) as endpoint:
            _announce(plan, endpoint)
            code = _supervise(plan, endpoint, resume)
    if code == 0:
        log.info("run %s finished: %s", config.run.run_id, files.root)
    return code
