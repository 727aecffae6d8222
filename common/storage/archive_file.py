"""archive.bin, the archive's file: length- and CRC-framed msgpack records, one per BC.

Each record is an 8-byte header (payload length, crc32 of the payload) and a msgpack map
``{"index", "dtype", "shape", "data"}`` whose data is the BC's zlib-compressed bytes. Every
payload begins with the same bytes (``MAGIC``), which is how ``salvage`` finds the next
record after a damaged one. What the archive does with a torn or damaged record is
``common.storage.archive``'s; this module only reads, writes and recognises records.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import msgpack
import numpy as np

from common.limits import BC_DTYPES, MAX_BC_DIM, MAX_BC_STEPS
from common.storage.runfiles import fsync_dir

__all__ = [
    "ArchiveError",
    "ArchiveFileError",
    "Salvage",
    "bc_problem",
    "checked_dtype",
    "could_begin_archive",
    "count_records",
    "damaged",
    "decode_record",
    "encode_record",
    "is_torn_tail",
    "leading_bcs",
    "not_an_archive",
    "problem",
    "read_all",
    "read_bcs",
    "read_record",
    "record_at",
    "salvage",
    "try_lock",
    "why",
    "write_all",
    "write_new",
]

log = logging.getLogger("nsres.archive")
_HEADER = struct.Struct("<II")  # payload length, crc32
_MAGIC = b"\x84\xa5index"
"""How every payload begins (a msgpack map of four keys, "index" first): the resync mark."""


class ArchiveError(ValueError):
    """An add or a query the archive cannot honour; the message says why."""


class ArchiveFileError(ArchiveError, OSError):
    """archive.bin is damaged or locked, or a write to it failed; the message says which."""


E = TypeVar("E", bound=ArchiveError)
"""The error type ``damaged`` makes."""


def checked_dtype(dtype: np.dtype) -> np.dtype:
    """dtype if a BC may have it (``common.limits.BC_DTYPES``, the wire's too)."""
    if dtype.name not in BC_DTYPES:
        allowed = ", ".join(sorted(BC_DTYPES))
        raise ArchiveError(f"BC dtype {dtype} not allowed (use one of {allowed})")
    return dtype


def _shape_problem(shape: tuple[int, ...]) -> str | None:
    """Why a BC may not have this shape, or None: the wire's limits (``common.limits``), a
    1-D BC of up to MAX_BC_STEPS entries or a 2-D one of up to MAX_BC_STEPS × MAX_BC_DIM,
    and not empty."""
    if (
        not 1 <= len(shape) <= 2
        or shape[0] > MAX_BC_STEPS
        or (len(shape) == 2 and shape[1] > MAX_BC_DIM)
    ):
        return f"a BC of shape {list(shape)}, beyond the BC limits"
    if 0 in shape:
        return f"an empty BC of shape {list(shape)}"
    return None


def bc_problem(bc: np.ndarray) -> str | None:
    """Why bc may not be archived (its shape, or NaN or inf in a float BC), or None: what a
    record may not hold, so that every record the archive writes reads back."""
    if why := _shape_problem(bc.shape):
        return why
    if bc.dtype.kind == "f" and not np.isfinite(bc).all():
        return f"a {bc.dtype} BC holding NaN or inf"
    return None


def encode_record(index: int, bc: np.ndarray) -> bytes:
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


def decode_record(payload: bytes) -> tuple[int, np.ndarray]:
    """(index, BC) of one record payload; ValueError for a dtype or shape a BC may not have,
    data that inflates to other than its shape's bytes (never more than that is inflated),
    or a float BC holding NaN or inf.
    """
    rec = msgpack.unpackb(payload)
    dtype = checked_dtype(np.dtype(rec["dtype"]))
    shape = tuple(int(n) for n in rec["shape"])
    if why := _shape_problem(shape):
        raise ValueError(why)
    nbytes = math.prod(shape) * dtype.itemsize
    inflater = zlib.decompressobj()
    data = inflater.decompress(rec["data"], nbytes + 1)
    if len(data) != nbytes or inflater.unconsumed_tail:
        raise ValueError(f"data that does not inflate to the {nbytes} bytes of its shape")
    bc = np.frombuffer(data, dtype=dtype).reshape(shape)
    if why := bc_problem(bc):
        raise ValueError(why)
    return int(rec["index"]), bc


def why(err: OSError) -> str:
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


def write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is written (a file may take fewer bytes at once)."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.EIO, "the write took no bytes")
        view = view[written:]


def write_new(path: Path, data: bytes) -> None:
    """Create path holding data, fsynced, its name fsynced too."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        write_all(fd, data)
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


def record_at(blob: bytes, offset: int) -> int | None:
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
        if record_at(blob, mark - _HEADER.size) is not None:
            return mark - _HEADER.size
        mark = blob.find(_MAGIC, mark + 1)
    return None


def problem(blob: bytes, offset: int) -> str:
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


TORN_ZEROS = 8
"""A complete final record whose CRC fails is torn only if it ends in this many zero bytes
(blocks a crash left unwritten read as zeros); a record's last bytes are zlib's checksum."""


def is_torn_tail(blob: bytes, offset: int) -> bool:
    """Whether the bytes from offset on can be one record cut short by a crash mid-append.

    That is: too short for its header, all zeros, a record that runs past the end of the
    file, or one that ends in unwritten (zero) blocks. A complete final record with a flipped
    byte was written whole, so acknowledged: it is damage, not a torn tail.
    """
    if _next_record(blob, offset) is not None:
        return False
    rest = len(blob) - offset
    if rest < _HEADER.size or blob.count(0, offset) == rest:
        return True
    length, _ = _HEADER.unpack_from(blob, offset)
    if length == 0 or rest > _HEADER.size + length:
        return False
    return rest < _HEADER.size + length or blob.endswith(bytes(TORN_ZEROS))


def leading_bcs(path: Path, count: int) -> list[np.ndarray]:
    """The first ``count`` BCs of an archive.bin, read only (never changed, nor locked): those
    up to the first record that is torn, damaged or out of order."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return []
    bcs: list[np.ndarray] = []
    offset = 0
    while len(bcs) < count and (end := record_at(blob, offset)) is not None:
        try:
            index, bc = read_record(blob, offset, end)
        except ValueError:
            break
        if index != len(bcs):
            break
        bcs.append(bc)
        offset = end
    return bcs


def not_an_archive(path: Path, size: int) -> str:
    """Why a file of size bytes holding no archive record is refused, in one line."""
    return f"{path}: not one archive record in its {size} bytes, so it is not an nsres archive file"


def could_begin_archive(blob: bytes) -> bool:
    """Whether bytes holding no whole record can be an archive's first record cut short by a
    crash or a live append: too short for a header, all zeros, or a payload that begins as
    every payload does (``_MAGIC``)."""
    payload = blob[_HEADER.size : _HEADER.size + len(_MAGIC)]
    return len(blob) < _HEADER.size or not any(blob) or _MAGIC.startswith(payload)


def read_bcs(path: Path) -> list[np.ndarray]:
    """Every BC of an archive.bin in order, read only (never changed, nor locked), as an
    analysis reads a run: a torn final record, which a live archive may be appending, is left
    out; damage anywhere else is an ArchiveError naming the file and the byte offset, and a
    file of other bytes than records one saying it is no archive (``not_an_archive``)."""
    blob = path.read_bytes()
    if not could_begin_archive(blob) and not count_records(blob):
        raise ArchiveError(f"{not_an_archive(path, len(blob))}; the file is left unchanged")
    bcs: list[np.ndarray] = []
    offset = 0
    while offset < len(blob):
        end = record_at(blob, offset)
        if end is None:
            if is_torn_tail(blob, offset):
                break
            raise damaged(
                path, offset, len(blob), f"{problem(blob, offset)} not at the end", ArchiveError
            )
        try:
            index, bc = read_record(blob, offset, end)
        except ValueError as err:
            raise damaged(path, offset, len(blob), str(err), ArchiveError) from None
        if index != len(bcs):
            raise damaged(
                path, offset, len(blob), f"index {index} where {len(bcs)} belongs", ArchiveError
            )
        bcs.append(bc)
        offset = end
    return bcs


def damaged(path: Path, offset: int, size: int, why: str, error: type[E]) -> E:
    """The one-line error for a record of archive.bin that is bad but not a torn tail."""
    return error(
        f"archive {path} is damaged at byte offset {offset} of {size}: {why}; the file is"
        f" left unchanged, and `nsres archive-repair {path.parent}` copies its good records"
        " to a new file"
    )


def read_record(blob: bytes, offset: int, end: int) -> tuple[int, np.ndarray]:
    """(index, BC) of the CRC-valid record blob[offset:end]; ValueError if it does not decode."""
    try:
        return decode_record(blob[offset + _HEADER.size : end])
    except Exception as err:  # msgpack, zlib and numpy raise many types
        detail = str(err) if type(err) is ValueError else type(err).__name__
        raise ValueError(f"a payload that does not decode ({detail})") from None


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
        end = record_at(blob, offset)
        if end is None:
            found = _next_record(blob, offset)
            stop = len(blob) if found is None else found
            out.dropped.append(
                f"bytes {offset}-{stop - 1} ({stop - offset} bytes): {problem(blob, offset)}"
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
        index, bc = read_record(blob, offset, end)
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
        count = count_records(blob, offset)
        out.dropped.append(
            f"bytes {offset}-{len(blob) - 1}: {count} records from index {index} on, which "
            f"follow the lost record {n} and cannot change their indices"
        )
        return False
    return True


def count_records(blob: bytes, offset: int = 0) -> int:
    """How many CRC-valid records start at or after offset (0: not an archive file)."""
    count, at = 0, offset
    while True:
        end = record_at(blob, at)
        if end is not None:
            count, at = count + 1, end
            continue
        found = _next_record(blob, at)
        if found is None:
            return count
        at = found
