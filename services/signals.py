"""SIGINT/SIGTERM handling shared by every service.

Before the zenoh session is open (still waiting for a router) there is nothing to finish or
hand back, so a signal ends the process at once. Afterwards the first signal asks the
service to stop cleanly (finish or hand back the current task, close the session); a second
one ends the process at once. SIGUSR1 prints every thread's stack to stderr and goes on
(``kill -USR1 PID``: where a service that seems stuck is waiting).
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import threading
from collections.abc import Callable
from types import FrameType

log = logging.getLogger("nsres")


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
        faulthandler.register(signal.SIGUSR1, all_threads=True)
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
