"""The run folder ``runs/<run-id>/``: resolved config, per-generation metrics CSV, checkpoints.

Plain file handling, no transport: the master writes here, ``plot``/``report`` read it.
Every file that must survive a crash is fsynced, and so is the folder that holds its name
(after a create or a rename); a file is rewritten as a new file renamed over the old one.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

from common.config import PROVENANCE, Config, ConfigError

__all__ = [
    "FAULT_FIELDS",
    "METRIC_FIELDS",
    "RESUMABLE",
    "RunFiles",
    "RunFolderError",
    "describe_code",
    "free_path",
    "fsync_dir",
    "make_dirs",
    "provenance",
    "replace_durably",
    "say_other_code",
    "to_toml",
    "write_durably",
    "written_by",
]

log = logging.getLogger("nsres.run")
config_log = logging.getLogger("nsres.config")

METRIC_FIELDS = [
    "generation",
    "parent",
    "parent_probability",
    "return_mean",
    "return_std",
    "return_min",
    "return_max",
    "eval_return",
    "best_eval_return",
    "knn_mean",
    "lid_mean",
    "archive_size",
    "episodes",
    "timesteps",
    "reward_weight",
    "knn_weight",
    "grad_norm",
    "update_norm",
    "dropped_results",
    "reassigned_tasks",
    "wall_s",
    "verify_mismatches",
]
"""CSV columns; every one but wall_s and the fault counters (dropped_results,
reassigned_tasks, verify_mismatches) is deterministic for a given config and seed."""

FAULT_FIELDS = ("dropped_results", "reassigned_tasks", "verify_mismatches")
"""The fault counters: what the services dropped, reassigned or caught; 0 in one process."""

RESUMABLE = ("preset", "run.generations", "run.out_dir")
"""Fields a resumed run may change: its label, how long it runs and where its folder is."""


class RunFolderError(ConfigError):
    """A file of a run folder is not as nsres writes it (damaged, edited, or another
    program's): the message names the file, and the line and column where there is one."""


def provenance() -> dict[str, dict[str, str]]:
    """The ``[provenance]`` table of a run's config.toml: the nsres version and git commit.

    Runs made on different machines can then be checked to come from the same code. It is
    not part of the config: loading a run's config.toml ignores it.
    """
    from common.version import git_commit, version

    return {PROVENANCE: {"nsres_version": version(), "git_commit": git_commit() or "unknown"}}


def written_by(path: Path) -> dict[str, Any]:
    """The ``[provenance]`` table of a config.toml: the code that wrote it ({} when the file
    has none, as a hand-written config, or cannot be read)."""
    import tomllib

    try:
        table = tomllib.loads(path.read_text()).get(PROVENANCE, {})
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}
    return table if isinstance(table, dict) else {}


def same_code(table: dict[str, Any], here: dict[str, str]) -> bool:
    """Whether a provenance table names the code ``here`` names (its version and commit)."""
    return all(table.get(key) == value for key, value in here.items())


def describe_code(table: dict[str, Any]) -> str:
    """``nsres 0.3.0 (commit abc…)`` for a provenance table."""
    return f"nsres {table.get('nsres_version')} (commit {table.get('git_commit')})"


def say_other_code(preset: str | Path) -> None:
    """Warn when the config.toml a fresh run starts from was written by other nsres code (its
    ``[provenance]``): the same config and seed give the same metrics only on code that
    gives the same results. CHANGELOG.md says which changes differ; a version label can
    span such a change while it is unreleased (0.2.0 did), so another commit is said too.
    A preset name, or a path that is no TOML file, says nothing."""
    path = Path(preset)
    if path.suffix != ".toml" or not path.is_file():
        return
    start, here = written_by(path), provenance()[PROVENANCE]
    if not start or same_code(start, here):
        return
    config_log.warning(
        "%s was written by %s; this is %s: a run of it gives that run's metrics only if the"
        " two give the same results (CHANGELOG.md says which changes differ); run its commit"
        " to repeat it exactly", path, describe_code(start), describe_code(here),
    )  # fmt: skip


def to_toml(data: dict[str, Any]) -> str:
    """A TOML document for a config dict: top-level scalars first, then one table per section."""
    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, values in data.items():
        if isinstance(values, dict):
            lines += ["", f"[{section}]"] + [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder, so the names created or renamed in it survive a crash."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as err:  # a filesystem that cannot fsync folders has nothing to flush
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def make_dirs(folder: str | Path) -> None:
    """``mkdir -p`` folder, fsyncing the parent of every folder it creates."""
    missing: list[Path] = []
    path = Path(folder)
    while not path.is_dir():
        missing.append(path)
        path = path.parent
    for path in reversed(missing):
        path.mkdir(exist_ok=True)
        fsync_dir(path.parent)


def replace_durably(tmp: str | Path, path: str | Path) -> None:
    """Rename the (already fsynced) tmp over path, then fsync the folder that holds both."""
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


def write_durably(path: Path, text: str) -> None:
    """Make path hold text, as a fsynced new file renamed over it (``replace_durably``): a
    crash or a failed write leaves the old file or the new one, never a torn one. A path
    that holds text already is left alone."""
    with contextlib.suppress(OSError, UnicodeDecodeError):
        if path.read_text() == text:
            return
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        replace_durably(tmp, path)
    except BaseException:  # a full disk, or Ctrl-C: no temporary file stays behind
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def free_path(path: str | Path, suffix: str) -> Path:
    """``path.suffix``, or ``path.suffix.N`` for the first N that is not taken yet."""
    base = Path(path)
    candidate, n = base.with_name(f"{base.name}.{suffix}"), 1
    while candidate.exists():
        candidate, n = base.with_name(f"{base.name}.{suffix}.{n}"), n + 1
    return candidate


def _write_all(fd: int, data: bytes, size: int) -> None:
    """Append data to fd and fsync it; on a failure (a full disk) cut the file back to
    size, so that no torn line stays, and raise."""
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    except OSError:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, size)
        raise


class RunFiles:
    """Paths and writers of one run folder."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.config_path = self.root / "config.toml"
        self.metrics_path = self.root / "metrics.csv"
        self.checkpoints = self.root / "checkpoints"
        self.latest = self.checkpoints / "latest.pt"
        self.best = self.checkpoints / "best.pt"
        self.archive_dir = self.root / "archive"
        self.logs = self.root / "logs"

    def holds_run(self) -> bool:
        """Whether a run already wrote generations or checkpoints here. Generation 0's row
        without a checkpoint is not one: a run stopped between that row and its first
        checkpoint has nothing to resume, and a fresh start plays it again (``create``)."""
        if self.latest.exists():
            return True
        return any(int(row["generation"]) != 0 for row in self.read_metrics())

    def archive_files(self) -> list[Path]:
        """The archive.bin of every replica folder (archive/, archive-NAME/) that holds records."""
        folders = [self.archive_dir, *sorted(self.root.glob(f"{self.archive_dir.name}-*"))]
        found = [folder / "archive.bin" for folder in folders]
        return [path for path in found if path.is_file() and path.stat().st_size > 0]

    def create(self, config: Config, resume: bool = False) -> str | None:
        """Make the folders and write the resolved config (ConfigError if it cannot).

        A resumed run keeps the provenance it started with; when the code that resumes it is
        other code, that code is added to ``resumed_with``, and the return value says so
        (None when the code is the same, or the run is fresh). A fresh run drops a generation-0
        row saved before any checkpoint (``holds_run``): it plays that generation again."""
        here = provenance()[PROVENANCE]
        table, changed = self._resumed_provenance(here) if resume else (here, None)
        try:
            for folder in (self.root, self.checkpoints, self.archive_dir, self.logs):
                make_dirs(folder)
            write_durably(self.config_path, to_toml({**config.to_dict(), PROVENANCE: table}))
            if not resume and self.metrics_path.exists() and not self.holds_run():
                self.truncate_metrics(0)  # a row saved before any checkpoint: played again
        except OSError as err:
            raise ConfigError(
                f"run.out_dir: cannot write the run folder {self.root}: {err.strerror or err}"
            ) from None
        return changed

    def _resumed_provenance(self, here: dict[str, str]) -> tuple[dict[str, Any], str | None]:
        """The run's provenance table with ``here`` (this code) recorded if it differs from
        the code the run started with, and a line saying so (None if it does not)."""
        table = dict(written_by(self.config_path))
        if not table or same_code(table, here):  # no readable start: this code is all there is
            return table or here, None
        start = {k: table.get(k) for k in here}
        seen = list(table.get("resumed_with", []))
        entry = describe_code(here)
        if entry not in seen:
            table["resumed_with"] = [*seen, entry]
        return table, f"the run started with {describe_code(start)} and resumes with {entry}"

    def load_config(self) -> Config:
        """The resolved config written by create(); ConfigError naming the file if it is not
        one (unreadable, not text, not TOML, empty, or another program's config.toml)."""
        import tomllib

        try:
            data = tomllib.loads(_read_text(self.config_path))
        except tomllib.TOMLDecodeError as err:
            raise RunFolderError(f"{self.config_path}: {err}") from None
        data.pop(PROVENANCE, None)
        if not data:  # create() writes every section: an empty config.toml is damage
            raise RunFolderError(f"{self.config_path} is empty: not a config nsres wrote")
        try:
            return Config.from_dict(data)
        except ConfigError as err:
            raise ConfigError(f"{self.config_path}: {err}") from None

    def append_metrics(self, row: dict[str, Any]) -> None:
        """Append one generation's row (header on first write), flushed to disk; a write
        that fails (a full disk) leaves the file as it was, and raises OSError."""
        created = not self.metrics_path.exists()
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        fd = os.open(
            self.metrics_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644
        )
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                writer.writeheader()
            writer.writerow({k: _cell(row.get(k, "")) for k in METRIC_FIELDS})
            _write_all(fd, text.getvalue().encode(), size)
        finally:
            os.close(fd)
        if created:
            fsync_dir(self.root)

    def truncate_metrics(self, generations: int) -> None:
        """Keep only rows of generations < generations (before resuming from a checkpoint).

        The kept rows go to a new file that is fsynced and renamed over ``metrics.csv``, so a
        crash at any point leaves either the old history or the truncated one, never less.
        """
        rows = [row for row in self.read_metrics() if int(row["generation"]) < generations]
        tmp = self.metrics_path.with_name(self.metrics_path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows({k: _cell(row.get(k, "")) for k in METRIC_FIELDS} for row in rows)
            f.flush()
            os.fsync(f.fileno())
        replace_durably(tmp, self.metrics_path)

    def read_metrics(self) -> list[dict[str, str]]:
        """Every row of the metrics CSV, as strings. Every written row ends its line, so a
        last line that does not was cut by a crash mid-write: it is left out, with a warning
        (a resume rewrites the file without it). Any other damage is a RunFolderError naming
        the line: a row of another width than the header, a cell that is not a number, a
        generation that is not the one after the row before's (repeated, missing, garbled)."""
        if not self.metrics_path.exists():
            return []
        text = _read_text(self.metrics_path)
        if text and not text.endswith("\n"):
            text, _, torn = text.rpartition("\n")
            log.warning("%s: its last line is cut short (%r), a crash mid-write: left out",
                        self.metrics_path, torn[:40])  # fmt: skip
            text = text + "\n" if text else ""
        return _metrics_rows(self.metrics_path, text)


def _read_text(path: Path) -> str:
    """A run folder file's text; RunFolderError if it is not a readable text file (a folder,
    no permission, binary). A missing file stays a FileNotFoundError."""
    try:
        with open(path, newline="") as f:
            return f.read()
    except FileNotFoundError:
        raise
    except OSError as err:
        raise RunFolderError(f"{path}: cannot read it: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise RunFolderError(f"{path} is not text: not a {path.name} nsres wrote") from None


def _metrics_rows(path: Path, text: str) -> list[dict[str, str]]:
    """The rows of a metrics CSV's text, each checked (see ``RunFiles.read_metrics``)."""
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, [])
    if header and "generation" not in header:
        raise RunFolderError(f"{path} has no generation column: not a metrics.csv of nsres")
    at = header.index("generation") if header else 0
    rows: list[dict[str, str]] = []
    lines: dict[int, int] = {}  # generation: the line that holds it
    for cells in reader:
        if not cells:
            continue  # a blank line holds no row
        where = f"{path} line {reader.line_num}"
        cell = cells[at] if at < len(cells) else ""
        lines[_generation(where, cell, lines)] = reader.line_num
        rows.append(_checked_cells(where, header, cells))
    return rows


def _checked_cells(where: str, header: list[str], cells: list[str]) -> dict[str, str]:
    """One metrics row as {column: cell}; RunFolderError if it is not as wide as the header
    or a cell is neither empty nor a number."""
    if len(cells) != len(header):
        raise RunFolderError(f"{where}: {len(cells)} cells where the header names"
                             f" {len(header)} columns: not a row nsres wrote")  # fmt: skip
    for column, cell in zip(header, cells, strict=True):
        try:
            float(cell or "nan")
        except ValueError:
            raise RunFolderError(f"{where}, column {column}: {cell[:40]!r} is not a"
                                 " number") from None  # fmt: skip
    return dict(zip(header, cells, strict=True))


def _generation(where: str, cell: str, lines: dict[int, int]) -> int:
    """A row's generation cell as a number; RunFolderError unless it is a non-negative
    integer one more than the last of lines (the generations before it and their lines).
    nsres appends the generations in order, and a resume truncates before it plays one
    again: none is ever written twice, none skipped."""
    if not (cell.isascii() and cell.isdigit()):
        raise RunFolderError(f"{where}: generation {cell[:40]!r} is not a non-negative"
                             " integer: not a row nsres wrote")  # fmt: skip
    generation, last = int(cell), next(reversed(lines), None)
    if generation in lines:
        raise RunFolderError(f"{where}: generation {generation} again (line"
                             f" {lines[generation]} holds it): a metrics.csv nsres wrote has"
                             " one row per generation")  # fmt: skip
    if last is not None and generation < last:
        raise RunFolderError(f"{where}: generation {generation} after generation {last}:"
                             " nsres writes the generations in order")  # fmt: skip
    if last is not None and generation > last + 1:
        gap = f"{last + 1}" if generation == last + 2 else f"{last + 1}–{generation - 1}"
        raise RunFolderError(f"{where}: generation {generation} follows generation {last}:"
                             f" the rows of generation {gap} are missing")  # fmt: skip
    return generation


def _cell(value: Any) -> Any:
    """Floats with full precision (repr) so reruns can be compared exactly; inf as text."""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    return value
