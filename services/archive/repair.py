"""``nsres archive-repair PATH``: copy the good records of a damaged ``archive.bin`` to a new file.

    nsres archive-repair runs/<run-id> [--dry-run]

PATH is a run folder, its ``archive/`` folder or the ``archive.bin`` file itself. The archive
refuses to open a file with a bad record in the middle (a flipped byte, a lost sector); this
command walks the file, keeps the records that can keep their indices 0, 1, 2, …, and prints
one line for every stretch of bytes or record it drops. The damaged file is kept, unchanged,
as ``archive.bin.damaged-<time>``; the kept records go to a new file, fsynced and renamed over
``archive.bin``. It refuses to run while an archive service holds the file open, and with
``--dry-run`` it only reports. Records after a lost one are dropped too, since every index
must stay in place (a novelty version is a prefix of the archive).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

from common.storage.archive_file import (
    Salvage,
    count_records,
    not_an_archive,
    read_all,
    salvage,
    try_lock,
)
from common.storage.runfiles import free_path, fsync_dir, replace_durably
from services.args import error_line

PROG = "nsres archive-repair"


class RepairError(Exception):
    """A path or a state the repair cannot work on; the message says why."""


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres archive-repair."""
    parser.add_argument(
        "path", metavar="PATH", help="a run folder, its archive/ folder, or archive.bin"
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="only report what a repair would drop"
    )


def find_archive(path: Path) -> Path:
    """The archive.bin that PATH names."""
    for candidate in (path, path / "archive.bin", path / "archive" / "archive.bin"):
        if candidate.is_file():
            return candidate
    if not path.exists():
        raise RepairError(f"{path}: no such file or folder")
    raise RepairError(f"{path}: no archive.bin there (give a run folder, archive/ or the file)")


def keep_aside(path: Path) -> Path:
    """Keep the file at path, unchanged, under a new name beside it (a hard link if possible)."""
    aside = free_path(path, "damaged-" + time.strftime("%Y%m%d-%H%M%S"))
    try:
        os.link(path, aside)
    except OSError:  # a filesystem without hard links: copy it
        shutil.copyfile(path, aside)
        with open(aside, "rb+") as f:
            os.fsync(f.fileno())
    fsync_dir(path.parent)
    return aside


def write_records(path: Path, result: Salvage) -> None:
    """Replace the file at path by the kept records, durably."""
    tmp = free_path(path, "repair-tmp")
    with open(tmp, "xb") as f:
        for record in result.records:
            f.write(record)
        f.flush()
        os.fsync(f.fileno())
    replace_durably(tmp, path)


def checkpoint_note(path: Path, kept: int, dry_run: bool = False) -> str | None:
    """A warning if the run folder's latest checkpoint needs more BCs than were kept (or,
    on a dry run, than a repair would keep)."""
    latest = path.absolute().parent.parent / "checkpoints" / "latest.pt"  # PATH archive.bin too
    if path.name != "archive.bin" or not latest.is_file():
        return None
    from common.storage.checkpoint import CheckpointError, load_checkpoint

    try:
        state, _ = load_checkpoint(latest)
    except CheckpointError as err:
        return f"note: cannot compare with {latest}: {err}"
    if state.archive_size <= kept:
        return None
    held = f"a repair would keep only {kept}" if dry_run else f"only {kept} are in it"
    return (
        f"warning: {latest} was taken with {state.archive_size} BCs in the archive and {held},"
        f" so the run cannot resume from it against {'the repaired' if dry_run else 'this'}"
        " archive"
    )


def report(path: Path, size: int, result: Salvage) -> None:
    """What the repair keeps and drops, one line each."""
    kept = len(result.records)
    span = f" (indices 0-{kept - 1})" if kept else ""
    print(f"{path}: {size} bytes; {kept} good records{span} are kept")
    for line in result.dropped:
        print(f"dropped: {line}")


def repair(path: Path, dry_run: bool) -> int:
    """Check the archive at path and, unless dry_run, replace it by its good records."""
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        if not try_lock(fd, exclusive=True):
            raise RepairError(f"{path} is open in a running archive service; stop it first")
        blob = read_all(fd)
        if blob and not count_records(blob):
            raise RepairError(f"{not_an_archive(path, len(blob))}; nothing was changed")
        result = salvage(blob)
        report(path, len(blob), result)
        if not result.dropped:
            print(f"{path} is intact: nothing to repair")
            _note(path, len(result.records))
            return 0
        if dry_run:
            print("dry run: nothing was changed")
            _note(path, len(result.records), dry_run=True)
            return 0
        aside = keep_aside(path)
        write_records(path, result)
    finally:
        os.close(fd)
    print(f"wrote {path} with {len(result.records)} records; the damaged file is kept as {aside}")
    _note(path, len(result.records))
    return 0


def _note(path: Path, kept: int, dry_run: bool = False) -> None:
    """Print the checkpoint's warning, if the archive holds fewer BCs than it needs."""
    note = checkpoint_note(path, kept, dry_run)
    if note:
        print(note)


def run(args: argparse.Namespace) -> int:
    """Entry point of nsres archive-repair: 0 done, 1 an I/O error, 2 a bad path or state."""
    try:
        return repair(find_archive(Path(args.path)), args.dry_run)
    except RepairError as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"{PROG}: {error_line(err)}", file=sys.stderr)
        return 1
