"""The master's run folder: refuse to start over another run, resume from its latest
checkpoint, and write the latest and best checkpoints every generation."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from common.algorithm.strategy import State
from common.config import Config, ConfigError
from common.storage.checkpoint import load_checkpoint, save_checkpoint
from common.storage.runfiles import RunFiles

__all__ = ["check_run_folder", "resumed_state", "save_checkpoints"]

log = logging.getLogger("nsres.master")


def check_run_folder(config: Config, resume: bool) -> None:
    """Refuse to start a fresh run on top of another one's metrics and checkpoints."""
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    if not resume and files.holds_run():
        raise ConfigError(
            f"run.run_id {config.run.run_id!r}: {files.root} already holds a run; "
            "pass --resume to continue it, or choose another --run-id"
        )


def resumed_state(config: Config, files: RunFiles, resume: bool) -> tuple[State, int] | None:
    """The latest checkpoint's state and last job id when resuming from one; else None."""
    if resume and files.latest.exists():
        state, extra = load_checkpoint(files.latest)
        files.truncate_metrics(state.generation)
        log.info("resumed run %s at generation %d", config.run.run_id, state.generation)
        return state, int(extra.get("job_id", -1))
    if resume:  # a sweep or compose resumes a run that never checkpointed so
        log.warning("--resume: no checkpoint at %s; starting run %s at generation 0",
                    files.latest, config.run.run_id)  # fmt: skip
    return None


def save_checkpoints(
    files: RunFiles, state: State, metrics: dict[str, Any], job_id: int, run: str
) -> float:
    """Write the latest checkpoint, and the best when this evaluation is the best; seconds."""
    start = time.perf_counter()
    save_checkpoint(files.latest, state, {"job_id": job_id, "run": run})
    if metrics["eval_return"] >= state.best_return or not files.best.exists():
        extra = {
            "job_id": job_id,
            "parent": metrics["parent"],
            "eval_return": metrics["eval_return"],
        }
        save_checkpoint(files.best, state, extra)
    return time.perf_counter() - start
