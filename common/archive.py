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

import errno
import fcntl
import logging
import os
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from common.novelty import as_sequence, sequence_novelty
from common.runfiles import free_path, fsync_dir, make_dirs
from common.sequence_index import SequenceIndex
from common.wire import BC_DTYPES

__all__ = [
    "ARCHIVE_DIR",
    "Archive",
    "ArchiveError",
    "ArchiveFileError",
    "Salvage",
    "read_all",
    "replica_dir",
    "salvage",
    "try_lock",
]

log = logging.getLogger("nsres.archive")
_HEADER = struct.Struct("<II")  # payload length, crc32
_MAGIC = b"\x84\xa5index"
"""How every payload begins (a msgpack map of four keys, "index" first): the resync mark."""


ARCHIVE_DIR = "archive"
"""Folder of a run that holds the archive (of the unnamed replica)."""


def replica_dir(run_root: str | Path, replica: str = "") -> Path:
    """Where one replica keeps archive.bin: ``archive/``, or ``archive-NAME/`` if named."""
    return Path(run_root) / (f"{ARCHIVE_DIR}-{replica}" if replica else ARCHIVE_DIR)


class ArchiveError(ValueError):
    """An add or a query the archive cannot honour; the message says why."""


class ArchiveFileError(ArchiveError, OSError):
    """archive.bin is damaged or locked, or a write to it failed; the message says which."""


def _checked_dtype(dtype: np.dtype) -> np.dtype:
    """dtype if a BC may have it (the wire's allow-list, ``common.wire.BC_DTYPES``)."""
    if dtype.name not in BC_DTYPES:
        allowed = ", ".join(sorted(BC_DTYPES))
        raise ArchiveError(f"BC dtype {dtype} not allowed (use one of {allowed})")
    return dtype


def _encode(index: int, bc: np.ndarray) -> bytes:
    """One framed record: the BC's numpy dtype string, shape and zlib-compressed bytes.

    Not ``wire.pack_array``: the file keeps its own record layout (numpy dtype strings, the
    "index" key first for ``_MAGIC``) so that every archive.bin written so far reads back.
    """
    payload = msgpack.packb(
        {
            "index": index,
            "dtype": bc.dtype.str,
            "shape": list(bc.shape),
            "data": zlib.compress(np.ascontiguousarray(bc).tobytes(), 1),
        }
    )
    return _HEADER.pack(len(payload), zlib.crc32(payload)) + payload


def _decode(payload: bytes) -> tuple[int, np.ndarray]:
    """(index, BC) of one record payload; a dtype a BC may not have is an ArchiveError."""
    rec = msgpack.unpackb(payload)
    dtype = _checked_dtype(np.dtype(rec["dtype"]))
    data = zlib.decompress(rec["data"])
    return int(rec["index"]), np.frombuffer(data, dtype=dtype).reshape(rec["shape"])


def _why(err: OSError) -> str:
    """An OSError in a few words."""
    return err.strerror or str(err) or type(err).__name__


def read_all(fd: int) -> bytes:
    """Every byte of the open file fd."""
    size, chunks, offset = os.fstat(fd).st_size, [], 0
    while offset < size:
        chunk = os.pread(fd, min(size - offset, 1 << 26), offset)
        if not chunk:
            break
        chunks.append(chunk)
        offset += len(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is written (a file may take fewer bytes at once)."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.EIO, "the write took no bytes")
        view = view[written:]


def _write_new(path: Path, data: bytes) -> None:
    """Create path holding data, fsynced, its name fsynced too."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        _write_all(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    fsync_dir(path.parent)


def try_lock(fd: int, exclusive: bool) -> bool:
    """flock fd without waiting; False if another open file holds a conflicting lock."""
    try:
        fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as err:  # a filesystem without locks: nothing to guard against there
        if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            raise
    return True


def _record_at(blob: bytes, offset: int) -> int | None:
    """End offset of the CRC-valid record that starts at offset, or None."""
    if offset + _HEADER.size > len(blob):
        return None
    length, crc = _HEADER.unpack_from(blob, offset)
    end = offset + _HEADER.size + length
    if length == 0 or end > len(blob):
        return None
    return end if zlib.crc32(memoryview(blob)[offset + _HEADER.size : end]) == crc else None


def _next_record(blob: bytes, offset: int) -> int | None:
    """Offset of the first CRC-valid record that starts after offset, or None."""
    mark = blob.find(_MAGIC, offset + 1 + _HEADER.size)
    while mark != -1:
        if _record_at(blob, mark - _HEADER.size) is not None:
            return mark - _HEADER.size
        mark = blob.find(_MAGIC, mark + 1)
    return None


def _problem(blob: bytes, offset: int) -> str:
    """Why the bytes at offset are not a valid record, in a few words."""
    rest = len(blob) - offset
    if rest < _HEADER.size:
        return f"{rest} bytes, too short for a record header"
    length, _ = _HEADER.unpack_from(blob, offset)
    if length == 0:
        return "a record of length 0"
    if length > rest - _HEADER.size:
        return f"a record length of {length} bytes that runs past the end of the file"
    return "a CRC mismatch"


def _is_torn_tail(blob: bytes, offset: int) -> bool:
    """Whether the bytes from offset on can be one record cut short by a crash mid-append."""
    if _next_record(blob, offset) is not None:
        return False
    rest = len(blob) - offset
    if rest < _HEADER.size or blob.count(0, offset) == rest:
        return True
    length, _ = _HEADER.unpack_from(blob, offset)
    return length > 0 and rest <= _HEADER.size + length


def _read_record(blob: bytes, offset: int, end: int) -> tuple[int, np.ndarray]:
    """(index, BC) of the CRC-valid record blob[offset:end]; ValueError if it does not decode."""
    try:
        return _decode(blob[offset + _HEADER.size : end])
    except Exception as err:  # msgpack, zlib and numpy raise many types
        raise ValueError(f"a payload that does not decode ({type(err).__name__})") from None


@dataclass
class Salvage:
    """What a repair of one archive file keeps and drops."""

    records: list[bytes] = field(default_factory=list)
    """The framed records kept, holding indices 0, 1, 2, … in order."""
    dropped: list[str] = field(default_factory=list)
    """One line per dropped stretch of bytes or record, naming its byte offsets."""
    bcs: list[np.ndarray] = field(default_factory=list)
    """The BCs of the kept records."""


def salvage(blob: bytes) -> Salvage:
    """The records of an archive file that can be kept in index order, and what is dropped."""
    out, offset = Salvage(), 0
    while offset < len(blob):
        end = _record_at(blob, offset)
        if end is None:
            found = _next_record(blob, offset)
            stop = len(blob) if found is None else found
            out.dropped.append(
                f"bytes {offset}-{stop - 1} ({stop - offset} bytes): {_problem(blob, offset)}"
            )
            offset = stop
        elif _salvage_one(out, blob, offset, end):
            offset = end
        else:
            break
    return out


def _salvage_one(out: Salvage, blob: bytes, offset: int, end: int) -> bool:
    """Keep or drop the CRC-valid record blob[offset:end]; False when nothing more can be kept."""
    where = f"record at bytes {offset}-{end - 1}"
    try:
        index, bc = _read_record(blob, offset, end)
    except ValueError as err:
        out.dropped.append(f"{where}: {err}")
        return True
    n = len(out.records)
    if index == n:
        out.records.append(blob[offset:end])
        out.bcs.append(bc)
    elif index < n and out.bcs[index].dtype == bc.dtype and np.array_equal(out.bcs[index], bc):
        out.dropped.append(f"{where}: a second copy of record {index}")
    elif index < n:
        out.dropped.append(f"{where}: index {index} again, with another BC (the first is kept)")
    else:
        count = _count_records(blob, offset)
        out.dropped.append(
            f"bytes {offset}-{len(blob) - 1}: {count} records from index {index} on, which "
            f"follow the lost record {n} and cannot change their indices"
        )
        return False
    return True


def _count_records(blob: bytes, offset: int) -> int:
    """How many CRC-valid records start at or after offset."""
    count, at = 0, offset
    while True:
        end = _record_at(blob, at)
        if end is not None:
            count, at = count + 1, end
            continue
        found = _next_record(blob, at)
        if found is None:
            return count
        at = found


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
            end = _record_at(blob, offset)
            if end is None:
                self._drop_torn_tail(blob, offset)
                break
            self._append(self._checked(blob, offset, end))
            offset = end
        self._size = offset

    def _checked(self, blob: bytes, offset: int, end: int) -> np.ndarray:
        """The BC of the CRC-valid record blob[offset:end], if it is the next one."""
        try:
            index, bc = _read_record(blob, offset, end)
        except ValueError as err:
            raise self._damaged(offset, len(blob), str(err)) from None
        if index != len(self.bcs):
            raise self._damaged(offset, len(blob), f"index {index} where {len(self.bcs)} belongs")
        return bc

    def _damaged(self, offset: int, size: int, why: str) -> ArchiveFileError:
        """The one-line error for a record that is bad but not a torn tail."""
        path, _ = self._file()
        return ArchiveFileError(
            f"archive {path} is damaged at byte offset {offset} of {size}: {why}; the file is"
            f" left unchanged, and `nsres archive-repair {path.parent}` copies its good"
            " records to a new file"
        )

    def _drop_torn_tail(self, blob: bytes, offset: int) -> None:
        """Save aside and cut off a torn final record; raise if the damage is anything else."""
        if not _is_torn_tail(blob, offset):
            raise self._damaged(offset, len(blob), f"{_problem(blob, offset)} not at the end")
        path, fd = self._file()
        aside = free_path(path, f"torn-{offset}")
        _write_new(aside, blob[offset:])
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
        _checked_dtype(bc.dtype)
        width = as_sequence(bc).shape[1]
        if self.bcs and width != as_sequence(self.bcs[0]).shape[1]:
            raise ArchiveError(
                f"BC width {width} differs from the archive's {as_sequence(self.bcs[0]).shape[1]}"
            )
        if index < len(self.bcs):
            if np.array_equal(self.bcs[index], bc):
                return False
            raise ArchiveError(f"archive index {index} already holds a different BC")
        if index > len(self.bcs):
            raise ArchiveError(f"archive index {index} skips ahead of size {len(self.bcs)}")
        if self._fd is not None:
            self._write(index, _encode(index, bc))
        self._append(bc)
        return True

    def _write(self, index: int, record: bytes) -> None:
        """Append record and fsync it; on failure cut back to the acknowledged bytes and stop."""
        if self.stopped is not None:
            raise ArchiveFileError(self.stopped)
        _, fd = self._file()
        step = "write"
        try:
            _write_all(fd, record)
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
                f"could not be cut back ({_why(again)}), so reopening keeps record {index}"
                " whole or drops it as a torn tail"
            )
        self.stopped = (
            f"archive {self.path}: the {step} of record {index} failed ({_why(err)}); the record"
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
    ) -> tuple[np.ndarray, np.ndarray]:
        """(KNN, LID) of each query against snapshot ``version`` (the first version BCs)."""
        version = len(self.bcs) if version is None else version
        if not 0 <= version <= len(self.bcs):
            raise ArchiveError(f"archive version {version} does not exist (size {len(self.bcs)})")
        fast = self._indexed and all(SequenceIndex.supports(q) for q in queries)
        if fast and version > 0:
            return self.index.novelty(queries, k, version, exclude)
        return sequence_novelty(queries, self.bcs[:version], k, exclude)

    def close(self) -> None:
        """Close the backing file (and release its lock)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
