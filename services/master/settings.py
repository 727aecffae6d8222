"""How the master runs, as opposed to the experiment it runs (``common.config``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.config import Config
from services.master.reporter import GenerationTimings

__all__ = ["BACKUP_FACTOR", "MasterSettings", "RunFailure"]


class RunFailure(RuntimeError):
    """The run cannot go on; the message says why and what to do (one line, exit code 1)."""


BACKUP_FACTOR = 4.0
"""A task held this many times the median task time may be copied to an idle worker."""


@dataclass(frozen=True)
class MasterSettings:
    """How this master runs (the experiment itself is ``config``)."""

    config: Config
    """The resolved experiment config (run.run_id set)."""
    resume: bool = False
    """Continue from runs/<run-id>/checkpoints/latest.pt instead of starting afresh."""
    lease_s: float = 600.0
    """Seconds a worker may hold a task before it is handed to another."""
    retry_s: float = 5.0
    """Timeout of one archive query; queries are retried until the archive answers."""
    progress: bool = True
    """Show a progress bar (when stderr is a terminal)."""
    tensorboard: bool = False
    """Also write every generation's metrics as TensorBoard scalars to runs/<id>/tensorboard/."""
    backup_after_s: float = 10.0
    """Least seconds a task is held before an idle worker may get a second copy of it (the
    bound is also BACKUP_FACTOR × the median task time)."""
    no_eligible_s: float = 300.0
    """How long the run waits, once every live worker has been banned for lying, for an
    honest one to join before it ends with an error (``RunFailure``)."""
    noise_cache: Path | None = None
    """Folder of the noise tables this machine's processes share (``common.storage.noisefile``);
    None draws the table in this process's memory."""
    on_generation: Callable[[GenerationTimings], None] | None = None
    """Called after every generation with where its time went (``nsres bench`` uses it)."""
