"""The master's watch on who can take tasks: it says loudly when no worker, or no honest one,
is left, and ends the run once every live worker has been banned for too long."""

from __future__ import annotations

import logging
import time
from typing import Any

from common.protocols.arbiter import Arbiter
from services.master.settings import RunFailure

log = logging.getLogger("nsres.master")

WAITING_NOTE_S = 10.0
"""Seconds between two notes about the workers while a job waits."""


class WorkerWatch:
    """Notes on the arbiter's live and eligible workers, at most every WAITING_NOTE_S."""

    def __init__(
        self, run: str, arbiter: Arbiter[Any], no_eligible_s: float, verifying: bool
    ) -> None:
        self.run, self.arbiter = run, arbiter
        self.no_eligible_s, self.verifying = no_eligible_s, verifying
        self.banned_since: float | None = None
        """When every live worker was first seen banned (None: some worker is eligible)."""
        self.last_note = time.monotonic()

    def job_starts(self) -> None:
        """A job's wait begins: its first note comes WAITING_NOTE_S later."""
        self.last_note = time.monotonic()

    def tick(self) -> None:
        """Note the workers if WAITING_NOTE_S have passed since the last note."""
        if time.monotonic() - self.last_note > WAITING_NOTE_S:
            self.note()
            self.last_note = time.monotonic()

    def note(self) -> None:
        """Say loudly when no worker, or no honest one, can take tasks; RunFailure once every
        live worker has been banned for ``no_eligible_s``."""
        alive, eligible = self.arbiter.alive(), self.arbiter.eligible()
        if not alive:
            log.info("waiting for workers (none alive) on run %s", self.run)
        if eligible or not alive:
            self.banned_since = None
            if len(eligible) == 1 and self.verifying and len(alive) > 1:
                log.warning("run %s: one eligible worker left (%s banned for lying): every"
                            " checked task waits, then the master replays it itself",
                            self.run, len(alive) - 1)  # fmt: skip
            return
        now = time.monotonic()
        self.banned_since = self.banned_since or now
        left = self.no_eligible_s - (now - self.banned_since)
        names = ", ".join(sorted(alive))
        if left <= 0:
            raise RunFailure(
                f"run {self.run}: no eligible worker for {self.no_eligible_s:g} s: every live"
                f" worker ({names}) was banned for lying; start honest workers and continue"
                " the run with --resume"
            )
        log.error("run %s: no eligible worker: every live worker (%s) was banned for lying;"
                  " the run ends in %.0f s unless an honest worker joins",
                  self.run, names, left)  # fmt: skip
