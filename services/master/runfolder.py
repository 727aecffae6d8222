"""The master's run folder: refuse to start over another run, resume from its latest
checkpoint (with the archive chain's head), and write the latest and best checkpoints every
generation."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

from common.algorithm.strategy import State
from common.config import Config, ConfigError, config_difference
from common.protocols.chain import DIGEST_BYTES, Chain, Head
from common.storage.archive_file import leading_bcs
from common.storage.checkpoint import CheckpointError, load_checkpoint, save_generation
from common.storage.runfiles import RESUMABLE, RunFiles
from common.storage.runfolder import check_metrics, check_start
from services.master.settings import RunFailure

__all__ = ["Resumed", "check_run_folder", "resumed_state", "save_checkpoints", "saving"]

CHAIN_KEY = "archive_chain"
"""The checkpoint's extra entry that holds the archive chain's head: {"size", "head"}."""

log = logging.getLogger("nsres.master")


def check_run_folder(config: Config, resume: bool) -> None:
    """Refuse a --resume with nothing to resume, another config or a metrics.csv that lacks
    rows its checkpoint has done, and a fresh run on top of another run's metrics,
    checkpoints or archive (``common.storage.runfolder``)."""
    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    check_start(files, config, resume)
    if resume:
        state, extra = _load(files)
        _check_resumed(config, files, extra.get("config"))
        check_metrics(files, state.generation)


class Resumed(NamedTuple):
    """Where a resumed run goes on from: the state, the last job id, the archive chain."""

    state: State
    job_id: int
    chain: Head


def resumed_state(config: Config, files: RunFiles, resume: bool) -> Resumed | None:
    """The latest checkpoint's state, last job id and archive chain head when resuming;
    else None.

    The checkpoint records the config its run started with: a config.toml edited since
    (any field but the generations) is refused, naming the field.
    """
    if not resume:
        return None
    state, extra = _load(files)
    _check_resumed(config, files, extra.get("config"))
    chain = _resumed_chain(config, files, state, extra.get(CHAIN_KEY))
    files.truncate_metrics(state.generation)
    log.info("resumed run %s at generation %d", config.run.run_id, state.generation)
    return Resumed(state, int(extra.get("job_id", -1)), chain)


def _resumed_chain(config: Config, files: RunFiles, state: State, stated: Any) -> Head:
    """The checkpoint's archive chain head; one written before the chain existed: the head
    of the first archive_size BCs of this folder's archive (a one-line error if it lacks
    them)."""
    where = f"--resume: {files.latest}"
    if stated is None:
        bcs = leading_bcs(files.archive_dir / "archive.bin", state.archive_size)
        if len(bcs) < state.archive_size:
            raise ConfigError(
                f"{where} states no archive chain (an older nsres wrote it) and"
                f" {files.archive_dir} holds {len(bcs)} of its {state.archive_size} BCs"
            )
        log.info("%s states no archive chain: it is that of %s", where, files.archive_dir)
        return Chain(config.run.run_id, bcs).head
    try:
        head = Head(int(stated["size"]), bytes.fromhex(stated["head"]))
    except (TypeError, KeyError, ValueError):
        raise ConfigError(f"{where} holds a damaged archive chain: {stated!r:.80}") from None
    if head.size != state.archive_size or len(head.value) != DIGEST_BYTES:
        raise ConfigError(f"{where}: its archive chain covers {head.size} BCs, its state"
                          f" {state.archive_size}")  # fmt: skip
    return head


def _load(files: RunFiles) -> tuple[State, dict[str, Any]]:
    """The latest checkpoint, or a one-line ConfigError saying why it cannot be read."""
    try:
        return load_checkpoint(files.latest)
    except CheckpointError as err:
        raise ConfigError(f"--resume: {err}") from None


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


@contextlib.contextmanager
def saving(files: RunFiles, config: Config, generation: int) -> Iterator[None]:
    """Around the writes of one generation (its metrics row, then its checkpoints): a write
    that fails (a full disk) ends the run with one line (RunFailure). The folder keeps the
    rows and the checkpoint of the generations before, and a resume plays this one again."""
    try:
        yield
    except (OSError, CheckpointError) as err:
        why = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise RunFailure(
            f"run {config.run.run_id}: generation {generation} could not be saved in"
            f" {files.root} ({why}); the run stops with the generations before it saved, and"
            " a resume plays this one again once the folder can be written"
        ) from None


def save_checkpoints(
    files: RunFiles,
    state: State,
    metrics: dict[str, Any],
    job_id: int,
    config: Config,
    chain: Head | None = None,
) -> float:
    """Write the latest checkpoint (with the run's config, which a resume is checked
    against, and the archive chain's head), and the best when this evaluation is the best;
    seconds."""
    start = time.perf_counter()
    extra: dict[str, Any] = {"job_id": job_id, "run": config.run.run_id, "config": config.to_dict()}
    if chain is not None:
        extra[CHAIN_KEY] = {"size": chain.size, "head": chain.value.hex()}
    save_generation(files, state, metrics, extra)
    return time.perf_counter() - start
