"""The master's run folder: refuse to start over another run, resume from its latest
checkpoint, and write the latest and best checkpoints every generation."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from common.algorithm.strategy import State
from common.analysis.sweeps import config_difference
from common.config import Config, ConfigError
from common.storage.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from common.storage.runfiles import RunFiles

__all__ = ["check_run_folder", "resumed_state", "save_checkpoints"]

log = logging.getLogger("nsres.master")


def check_run_folder(config: Config, resume: bool) -> None:
    """Refuse a --resume with nothing to resume, and a fresh run on top of another run's
    metrics, checkpoints or archive."""
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    if resume:
        if not files.latest.exists():
            raise ConfigError(
                f"--resume: no checkpoint at {files.latest}: run {config.run.run_id!r} has"
                " nothing to continue (check --run-id and --out-dir; a run that stopped before"
                " its first generation ended starts afresh without --resume)"
            )
        _check_resumed(config, files, _load(files)[1].get("config"))
        return
    if files.holds_run():
        raise ConfigError(
            f"run.run_id {config.run.run_id!r}: {files.root} already holds a run; "
            "pass --resume to continue it, or choose another --run-id"
        )
    stale = files.archive_files()
    if stale and (why := _another_run(files, config)):
        raise ConfigError(
            f"run.run_id {config.run.run_id!r}: {stale[0]} holds the archive of another run"
            f" ({why}); move it away, or choose another --run-id"
        )


def _another_run(files: RunFiles, config: Config) -> str | None:
    """Why the folder's config is not this run's (no config.toml, or a field that differs)."""
    if not files.config_path.exists():
        return f"{files.config_path} is missing"
    try:
        return config_difference(files.load_config(), config, ("preset", "run.out_dir"))
    except ConfigError as err:
        return str(err)


def resumed_state(config: Config, files: RunFiles, resume: bool) -> tuple[State, int] | None:
    """The latest checkpoint's state and last job id when resuming; else None.

    The checkpoint records the config its run started with: a config.toml edited since
    (any field but the generations) is refused, naming the field.
    """
    if not resume:
        return None
    state, extra = _load(files)
    _check_resumed(config, files, extra.get("config"))
    files.truncate_metrics(state.generation)
    log.info("resumed run %s at generation %d", config.run.run_id, state.generation)
    return state, int(extra.get("job_id", -1))


def _load(files: RunFiles) -> tuple[State, dict[str, Any]]:
    """The latest checkpoint, or a one-line ConfigError saying why it cannot be read."""
    try:
        return load_checkpoint(files.latest)
    except CheckpointError as err:
        raise ConfigError(f"--resume: {err}") from None


RESUMABLE = ("preset", "run.generations", "run.out_dir")
"""Fields a resumed run may change: its label, how long it runs and where its folder is."""


def _check_resumed(config: Config, files: RunFiles, started: dict[str, Any] | None) -> None:
    """Refuse a config that is not the one in the checkpoint (older checkpoints: skip)."""
    if started is None:
        return
    try:
        original = Config.from_dict(started)
    except ConfigError as err:
        where = f"--resume: {files.latest} holds a config this nsres cannot read"
        raise ConfigError(f"{where}: {err}") from None
    difference = config_difference(config, original, RESUMABLE, ("now", "at start"))
    if difference is not None:
        raise ConfigError(
            f"--resume: {files.config_path} is not the config run {config.run.run_id!r} started"
            f" with ({difference}); restore it: a resumed run may change only its generations"
        )


def save_checkpoints(
    files: RunFiles, state: State, metrics: dict[str, Any], job_id: int, config: Config
) -> float:
    """Write the latest checkpoint (with the run's config, which a resume is checked
    against), and the best when this evaluation is the best; seconds."""
    start = time.perf_counter()
    extra = {"job_id": job_id, "run": config.run.run_id, "config": config.to_dict()}
    save_checkpoint(files.latest, state, extra)
    if metrics["eval_return"] >= state.best_return or not files.best.exists():
        extra = {
            "job_id": job_id,
            "parent": metrics["parent"],
            "eval_return": metrics["eval_return"],
        }
        save_checkpoint(files.best, state, extra)
    return time.perf_counter() - start
