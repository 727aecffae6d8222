"""The novelty archive A of past BCs (Algorithm 1), append-only and durable.

Because the archive only grows, a versioned snapshot is just a prefix: version v is the first
v BCs, so every novelty of a generation is computed against the archive as it stood when the
generation began, however many BCs arrive meanwhile. ``add`` is idempotent by index (a retry
after a crash does not add twice). With a path, each BC is appended to ``archive.bin`` as a
length- and CRC-framed msgpack record and fsynced before ``add`` returns; on open, a torn or
corrupt tail (a crash mid-write) is cut off with a warning and everything before it is kept.

Novelty queries on uint8 (RAM) BCs go through ``common.novelty.SequenceIndex``, kept next
to the list: exact pruned search, the same answers as the plain ``sequence_novelty``.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import msgpack
import numpy as np

from common.novelty import SequenceIndex, as_sequence, sequence_novelty

__all__ = ["Archive", "ArchiveError"]

log = logging.getLogger("nsres.archive")
_HEADER = struct.Struct("<II")  # payload length, crc32
ALLOWED_DTYPES = ("uint8", "float32", "float64")


class ArchiveError(ValueError):
    """An add or a query the archive cannot honour; the message says why."""


def _encode(index: int, bc: np.ndarray) -> bytes:
    """One framed record."""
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
    """(index, BC) of one record payload."""
    rec = msgpack.unpackb(payload)
    data = zlib.decompress(rec["data"])
    return int(rec["index"]), np.frombuffer(data, dtype=np.dtype(rec["dtype"])).reshape(
        rec["shape"]
    )


class Archive:
    """An append-only list of BCs, optionally persisted to ``path/archive.bin``."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.bcs: list[np.ndarray] = []
        self.index = SequenceIndex()
        """The fast path's summaries of the BCs, while every BC is uint8."""
        self._indexed = True
        self.path = Path(path) / "archive.bin" if path is not None else None
        self._file = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._load()
            self._file = open(self.path, "ab")  # noqa: SIM115 - held open for appends

    def __len__(self) -> int:
        return len(self.bcs)

    def _load(self) -> None:
        """Read every whole record; truncate a torn tail so later appends stay readable."""
        if not self.path.exists():
            return
        blob = self.path.read_bytes()
        offset = 0
        while offset + _HEADER.size <= len(blob):
            length, crc = _HEADER.unpack_from(blob, offset)
            payload = blob[offset + _HEADER.size : offset + _HEADER.size + length]
            if len(payload) < length or zlib.crc32(payload) != crc:
                break
            index, bc = _decode(payload)
            if index != len(self.bcs):
                break
            self._append(bc)
            offset += _HEADER.size + length
        if offset < len(blob):
            log.warning(
                "archive %s: dropped a torn or corrupt tail of %d bytes after %d BCs",
                self.path,
                len(blob) - offset,
                len(self.bcs),
            )
            with open(self.path, "r+b") as f:
                f.truncate(offset)

    def add(self, index: int, bc: np.ndarray) -> bool:
        """Append bc as entry index, durably; returns False if index already holds this BC."""
        bc = np.ascontiguousarray(bc)
        if bc.dtype.name not in ALLOWED_DTYPES:
            raise ArchiveError(f"BC dtype {bc.dtype} not allowed (use one of {ALLOWED_DTYPES})")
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
        if self._file is not None:
            self._file.write(_encode(index, bc))
            self._file.flush()
            os.fsync(self._file.fileno())
        self._append(bc)
        return True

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
        """Close the backing file."""
        if self._file is not None:
            self._file.close()
            self._file = None
