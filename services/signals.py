"""SIGINT/SIGTERM handling shared by every service.

Before the zenoh session is open (still waiting for a router) there is nothing to finish or
hand back, so a signal ends the process at once. Afterwards the first signal asks the
service to stop cleanly (finish or hand back the current task, close the session); a second
one ends the process at once. SIGUSR1 prints every thread's stack to stderr and goes on
(``kill -USR1 PID``: where a service that seems stuck is waiting).

A child that ``services.processes.spawn`` started also watches its *lifeline*: the read end
of a pipe whose write end only its parent holds. When the parent dies, even by ``kill -9``,
the pipe reads end-of-file and the child stops as on SIGTERM (``watch_lifeline``).
"""

from __future__ import annotations

import contextlib
import faulthandler
import io
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType

log = logging.getLogger("nsres")

LIFELINE_ENV = "NSRES_LIFELINE"
"""The environment variable that names the lifeline's file descriptor."""


def watch_lifeline() -> None:
    """If this process has a lifeline, stop it (SIGTERM to itself) once its parent is gone."""
    fd = os.environ.pop(LIFELINE_ENV, "")
    if not fd.isdigit():
        return

    def watch() -> None:
        try:
            while os.read(int(fd), 64):
                pass
        except OSError:
            return  # not a descriptor of ours: no lifeline
        log.warning("the process that started this one is gone; stopping")
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="lifeline", daemon=True).start()


def dump_stacks_on_usr1() -> None:
    """From now on SIGUSR1 prints every thread's stack to this process's stderr and goes on
    (none when stderr is no file, as under a test's captured output)."""
    if sys.__stderr__ is None:
        return
    with contextlib.suppress(ValueError, io.UnsupportedOperation):
        faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)


class Shutdown:
    """One per process: ``install()`` it first, call ``opened()`` once the session is up."""

    def __init__(self, name: str, on_stop: Callable[[], None] | None = None) -> None:
        self.name = name
        self.event = threading.Event()
        self.on_stop = on_stop
        self.session_open = False

    def install(self) -> Shutdown:
        """Handle SIGINT and SIGTERM from now on; SIGUSR1 dumps the threads' stacks."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        dump_stacks_on_usr1()
        return self

    def opened(self) -> None:
        """The session is open: signals now stop the service cleanly."""
        self.session_open = True

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if not self.session_open or self.event.is_set():
            log.info("%s: %s, leaving now", self.name, name)
            logging.shutdown()
            os._exit(128 + signum)
        log.info("%s: %s, stopping cleanly (again to leave at once)", self.name, name)
        self.event.set()
        if self.on_stop is not None:
            self.on_stop()
