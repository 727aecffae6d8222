"""Whether a run may start in its folder: the checks ``nsres run``, its master and
``nsres.run_local`` make before they change anything there.

A resume needs a checkpoint to go on from, at least the generations the run has done, the
metrics row of every generation its checkpoint has done, and in process the archive BCs its
checkpoint counts; a fresh run refuses a folder that holds
another run's metrics, checkpoints or archive. A run stopped before its first checkpoint has
none to go on from: it starts afresh, and its archive, whose BCs the same config plays
again, is kept.
"""

from __future__ import annotations

from typing import NamedTuple

from common.config import Config, ConfigError, config_difference
from common.storage.archive_file import leading_bcs
from common.storage.runfiles import RunFiles

__all__ = [
    "CLI_FLAGS",
    "RunFlags",
    "check_archive",
    "check_generations",
    "check_metrics",
    "check_start",
]


class RunFlags(NamedTuple):
    """What the messages tell the user to give: the CLI's flags or the API's arguments."""

    resume: str
    """How a run is resumed (``--resume``)."""
    run_id: str
    """How its id is given (``--run-id``)."""
    out_dir: str
    """How its folder's parent is given (``--out-dir``)."""
    generations: str
    """How the generations are given, before a number (``--generations ``)."""


CLI_FLAGS = RunFlags("--resume", "--run-id", "--out-dir", "--generations ")


def check_start(files: RunFiles, config: Config, resume: bool, flags: RunFlags = CLI_FLAGS) -> None:
    """Refuse a resume with no checkpoint to go on from, and a fresh run on top of another
    run's metrics, checkpoints or archive (ConfigError, one line)."""
    run = config.run.run_id
    if resume:
        if not files.latest.exists():
            raise ConfigError(
                f"{flags.resume}: no checkpoint at {files.latest}: run {run!r} has nothing to"
                f" continue (check {flags.run_id} and {flags.out_dir}; a run that stopped before"
                f" its first generation ended starts afresh without {flags.resume})"
            )
        return
    if files.holds_run():
        raise ConfigError(
            f"run.run_id {run!r}: {files.root} already holds a run; pass {flags.resume} to"
            f" continue it, or choose another {flags.run_id}"
        )
    stale = files.archive_files()
    if stale and (why := _another_run(files, config)):
        raise ConfigError(
            f"run.run_id {run!r}: {stale[0]} holds the archive of another run ({why}); move it"
            f" away, or choose another {flags.run_id}"
        )


def _another_run(files: RunFiles, config: Config) -> str | None:
    """Why the folder's config is not this run's (no config.toml, or a field that differs)."""
    if not files.config_path.exists():
        return f"{files.config_path} is missing"
    try:
        return config_difference(files.load_config(), config, ("preset", "run.out_dir"))
    except ConfigError as err:
        return str(err)


def check_generations(
    files: RunFiles, generations: int, done: int = 0, flags: RunFlags = CLI_FLAGS
) -> None:
    """Refuse a resumed run fewer generations than it has done: its metrics.csv's rows, or
    ``done`` (its checkpoint's generation) if that is more."""
    done = max(done, len({row.get("generation") for row in files.read_metrics()}))
    if generations < done:
        raise ConfigError(
            f"{flags.resume}: run.generations = {generations} is fewer than the {done}"
            f" generations run {files.root.name} has done ({files.metrics_path}); give"
            f" {flags.generations}{done} or more"
        )


def check_archive(files: RunFiles, size: int, generations: int, flags: RunFlags) -> None:
    """Refuse to resume in process when the folder's archive/archive.bin holds fewer than the
    ``size`` BCs the checkpoint after ``generations`` counts (missing, cut short, damaged)."""
    path = files.archive_dir / "archive.bin"
    have = len(leading_bcs(path, size))
    if have < size:
        held = f"holds {have} of" if path.exists() else "is missing, and"
        raise ConfigError(
            f"{flags.resume}: {path} {held} the {size} BCs the checkpoint after {generations}"
            " generations needs: put the run's archive back (nothing was changed)"
        )


def check_metrics(files: RunFiles, done: int, flags: RunFlags = CLI_FLAGS) -> None:
    """Refuse to resume when metrics.csv lacks the row of a generation the checkpoint after
    ``done`` generations has done (the file missing, emptied or cut short): the resumed run
    would append its rows after a gap, and every reader of the folder refuses such a file."""
    have = {int(row["generation"]) for row in files.read_metrics()}
    missing = [g for g in range(done) if g not in have]
    if not missing:
        return
    if files.metrics_path.exists():
        plural = len(missing) > 1
        span = f"{missing[0]}–{missing[-1]}" if plural else str(missing[0])
        rows = f"rows of generations {span}" if plural else f"row of generation {span}"
        what = f"lacks the {rows} of the {done} its checkpoint has done"
    else:
        what = f"is missing: it held the rows of the {done} generations its checkpoint has done"
    raise ConfigError(f"{flags.resume}: {files.metrics_path} {what}; put the run's metrics.csv"
                      " back (nothing was changed)")  # fmt: skip
