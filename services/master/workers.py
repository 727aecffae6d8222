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
        """Check the banned-worker deadline (at every tick: ``--banned-wait`` is kept to the
        tick, not to the note), and note the workers every WAITING_NOTE_S."""
        now = time.monotonic()
        if now - self.last_note > WAITING_NOTE_S:
            self.note(now)  # checks the deadline too
            self.last_note = now
        else:
            self._deadline(now)

    def _deadline(self, now: float) -> None:
        """Start the clock when every live worker is banned (saying so at once), stop it
        when one is eligible again; RunFailure once it has run ``no_eligible_s``."""
        alive, eligible = self.arbiter.alive(), self.arbiter.eligible()
        if eligible or not alive:
            self.banned_since = None
            return
        if self.banned_since is None:
            self.banned_since = now
            self._say_banned(alive, self.no_eligible_s)
        if now - self.banned_since >= self.no_eligible_s:
            names = ", ".join(sorted(alive))
            raise RunFailure(
                f"run {self.run}: no eligible worker for {self.no_eligible_s:g} s: every live"
                f" worker ({names}) was banned for lying; start honest workers and continue"
                " the run with --resume"
            )

    def note(self, now: float | None = None) -> None:
        """Say loudly when no worker, or no honest one, can take tasks; RunFailure once every
        live worker has been banned for ``no_eligible_s``."""
        now = time.monotonic() if now is None else now
        was_banned = self.banned_since is not None
        self._deadline(now)
        alive, eligible = self.arbiter.alive(), self.arbiter.eligible()
        if not alive:
            log.info("waiting for workers (none alive) on run %s", self.run)
        elif not eligible and was_banned and self.banned_since is not None:
            self._say_banned(alive, self.no_eligible_s - (now - self.banned_since))
        elif len(eligible) == 1 and self.verifying and len(alive) > 1:
            log.warning("run %s: one eligible worker left (%s banned for lying): every"
                        " checked task waits, then the master replays it itself",
                        self.run, len(alive) - 1)  # fmt: skip

    def _say_banned(self, alive: frozenset[str], left: float) -> None:
        log.error("run %s: no eligible worker: every live worker (%s) was banned for lying;"
                  " the run ends in %.0f s unless an honest worker joins",
                  self.run, ", ".join(sorted(alive)), left)  # fmt: skip
