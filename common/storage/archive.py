"""The novelty archive A of past BCs (Algorithm 1), append-only and durable.

Because the archive only grows, a versioned snapshot is just a prefix: version v is the first
v BCs, so every novelty of a generation is computed against the archive as it stood when the
generation began, however many BCs arrive meanwhile. ``add`` is idempotent by index (a retry
after a crash does not add twice).

With a path, each BC is appended to ``archive.bin`` as a length- and CRC-framed msgpack
record, and ``add`` returns only once it is fsynced (the folder is fsynced on open, so the
file's name is durable too). No acknowledged record is ever dropped:

- On open, only a torn *final* record (a crash mid-append: the bytes after the last good
  record fit in one record and no valid record follows) is cut off, with a warning; its bytes
  are saved to ``archive.bin.torn-<offset>`` first.
- Any other bad record (a flipped byte, a lost sector) stops the open with an
  :class:`ArchiveFileError` that names the file and the byte offset, and the file is left
  unchanged. ``nsres archive-repair`` (:func:`salvage`) copies the good records to a new file.
- A failed write or fsync is not acknowledged: the file is cut back to the end of the last
  acknowledged record and the archive takes no more adds until it is reopened (as PostgreSQL
  stops after a failed fsync: the kernel may have dropped the unwritten pages, so only a
  fresh read of the file says what is on disk).

The open file holds a shared ``flock``; ``nsres archive-repair`` takes it exclusively, so a
repair never runs under a live archive.

Novelty queries on uint8 (RAM) BCs go through ``common.sequence_index.SequenceIndex``, kept next
to the list: exact pruned search, the same answers as the plain ``sequence_novelty``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common.algorithm.novelty import as_sequence, sequence_novelty
from common.storage.archive_file import (
    ArchiveError,
    ArchiveFileError,
    bc_problem,
    checked_dtype,
    damaged,
    encode_record,
    is_torn_tail,
    problem,
    read_all,
    read_record,
    record_at,
    try_lock,
    why,
    write_all,
    write_new,
)
from common.storage.runfiles import free_path, fsync_dir, make_dirs
from common.storage.sequence_index import SequenceIndex

__all__ = ["ARCHIVE_DIR", "Archive", "ArchiveError", "ArchiveFileError", "replica_dir"]

log = logging.getLogger("nsres.archive")

ARCHIVE_DIR = "archive"
"""Folder of a run that holds the archive (of the unnamed replica)."""


def replica_dir(run_root: str | Path, replica: str = "") -> Path:
    """Where one replica keeps archive.bin: ``archive/``, or ``archive-NAME/`` if named."""
    return Path(run_root) / (f"{ARCHIVE_DIR}-{replica}" if replica else ARCHIVE_DIR)


class Archive:
    """An append-only list of BCs, optionally persisted to ``path/archive.bin``."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.bcs: list[np.ndarray] = []
        self.index = SequenceIndex()
        """The fast path's summaries of the BCs, while every BC is uint8."""
        self._indexed = True
        self.path = Path(path) / "archive.bin" if path is not None else None
        self.stopped: str | None = None
        """Why adds are refused (a write or fsync failed), or None."""
        self._fd: int | None = None
        self._size = 0
        """Bytes of the file that hold acknowledged records."""
        if self.path is not None:
            self._open(self.path)

    def __len__(self) -> int:
        return len(self.bcs)

    def _file(self) -> tuple[Path, int]:
        """archive.bin's path and open descriptor (only a file-backed archive writes)."""
        if self.path is None or self._fd is None:
            raise ArchiveFileError("this archive has no open file")
        return self.path, self._fd

    def _open(self, path: Path) -> None:
        """Open (creating it if need be) and share-lock archive.bin, then load it."""
        make_dirs(path.parent)
        self._fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            if not try_lock(self._fd, exclusive=False):
                raise ArchiveFileError(
                    f"archive {path} is locked by a running nsres archive-repair"
                )
            fsync_dir(path.parent)
            self._load(read_all(self._fd))
        except BaseException:
            self.close()
            raise

    def _load(self, blob: bytes) -> None:
        """Keep every record; cut off a torn final record; refuse a file damaged elsewhere."""
        offset = 0
        while offset < len(blob):
            end = record_at(blob, offset)
            if end is None:
                self._drop_torn_tail(blob, offset)
                break
            self._append(self._checked(blob, offset, end))
            offset = end
        self._size = offset

    def _checked(self, blob: bytes, offset: int, end: int) -> np.ndarray:
        """The BC of the CRC-valid record blob[offset:end], if it is the next one."""
        try:
            index, bc = read_record(blob, offset, end)
        except ValueError as err:
            raise self._damaged(offset, len(blob), str(err)) from None
        if index != len(self.bcs):
            raise self._damaged(offset, len(blob), f"index {index} where {len(self.bcs)} belongs")
        if self.bcs and (why := _misfit(bc, self.bcs[0])):
            raise self._damaged(offset, len(blob), why)
        return bc

    def _damaged(self, offset: int, size: int, why: str) -> ArchiveFileError:
        """The one-line error for a record that is bad but not a torn tail."""
        path, _ = self._file()
        return damaged(path, offset, size, why, ArchiveFileError)

    def _drop_torn_tail(self, blob: bytes, offset: int) -> None:
        """Save aside and cut off a torn final record; raise if the damage is anything else."""
        if not is_torn_tail(blob, offset):
            raise self._damaged(offset, len(blob), f"{problem(blob, offset)} not at the end")
        path, fd = self._file()
        aside = free_path(path, f"torn-{offset}")
        write_new(aside, blob[offset:])
        os.ftruncate(fd, offset)
        os.fsync(fd)
        log.warning(
            "archive %s: dropped a torn or corrupt tail of %d bytes after %d BCs "
            "(an unacknowledged record cut short by a crash; its bytes are kept in %s)",
            self.path,
            len(blob) - offset,
            len(self.bcs),
            aside.name,
        )

    def add(self, index: int, bc: np.ndarray) -> bool:
        """Append bc as entry index, durably; returns False if index already holds this BC."""
        bc = np.ascontiguousarray(bc)
        checked_dtype(bc.dtype)
        if why := bc_problem(bc):  # before anything is written: every record must read back
            raise ArchiveError(f"cannot archive {why}")
        if self.bcs and (why := _misfit(bc, self.bcs[0])):
            raise ArchiveError(why)
        if index < len(self.bcs):
            if np.array_equal(self.bcs[index], bc):
                return False
            raise ArchiveError(f"archive index {index} already holds a different BC")
        if index > len(self.bcs):
            raise ArchiveError(f"archive index {index} skips ahead of size {len(self.bcs)}")
        if self._fd is not None:
            self._write(index, encode_record(index, bc))
        self._append(bc)
        return True

    def _write(self, index: int, record: bytes) -> None:
        """Append record and fsync it; on failure cut back to the acknowledged bytes and stop."""
        if self.stopped is not None:
            raise ArchiveFileError(self.stopped)
        _, fd = self._file()
        step = "write"
        try:
            write_all(fd, record)
            step = "fsync"
            os.fsync(fd)
        except OSError as err:
            raise self._stop(index, step, err) from None
        self._size += len(record)

    def _stop(self, index: int, step: str, err: OSError) -> ArchiveFileError:
        """Cut the file back to its acknowledged records, refuse adds from now on, say why."""
        _, fd = self._file()
        try:
            os.ftruncate(fd, self._size)
            os.fsync(fd)
            undo = f"was cut back to its {len(self.bcs)} acknowledged records"
        except OSError as again:
            undo = (
                f"could not be cut back ({why(again)}), so reopening keeps record {index}"
                " whole or drops it as a torn tail"
            )
        self.stopped = (
            f"archive {self.path}: the {step} of record {index} failed ({why(err)}); the record"
            f" is not acknowledged, the file {undo}, and no more adds are taken until the"
            " archive is restarted"
        )
        log.error("%s", self.stopped)
        return ArchiveFileError(self.stopped)

    def _append(self, bc: np.ndarray) -> None:
        """Keep bc, and index it while the archive holds only uint8 BCs."""
        if not bc.flags.writeable:  # decoded in place from a message: own it (torch reads it)
            bc = bc.copy()
        self.bcs.append(bc)
        self._indexed = self._indexed and SequenceIndex.supports(bc)
        if self._indexed:
            self.index.add(bc)

    def novelty(
        self,
        queries: Sequence[np.ndarray],
        k: int,
        version: int | None = None,
        exclude: Sequence[int] | None = None,
        clip: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(KNN, LID) of each query against snapshot ``version`` (the first version BCs);
        ``clip`` as in ``lid_from_distances``."""
        version = len(self.bcs) if version is None else version
        if not 0 <= version <= len(self.bcs):
            raise ArchiveError(f"archive version {version} does not exist (size {len(self.bcs)})")
        fast = self._indexed and all(SequenceIndex.supports(q) for q in queries)
        if fast and version > 0:
            return self.index.novelty(queries, k, version, exclude, clip)
        return sequence_novelty(queries, self.bcs[:version], k, exclude, clip)

    def close(self) -> None:
        """Close the backing file (and release its lock)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _misfit(bc: np.ndarray, first: np.ndarray) -> str | None:
    """Why bc cannot join an archive whose first BC is first: another width or dtype."""
    width, theirs = as_sequence(bc).shape[1], as_sequence(first).shape[1]
    if width != theirs:
        return f"BC width {width} differs from the archive's {theirs}"
    if bc.dtype != first.dtype:
        return f"BC dtype {bc.dtype} differs from the archive's {first.dtype}"
    return None
