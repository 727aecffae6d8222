"""A crafted archive.bin is refused at open, in one line, without inflating more than a
record's shape says: a record whose data inflates far beyond it (a zip bomb), a shape beyond
the BC limits, records of two widths or dtypes, and records that hold no BC a run may have
(an empty one, or NaN)."""

from __future__ import annotations

import struct
import time
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.storage.archive import Archive
from common.storage.archive_file import ArchiveFileError, encode_record


def record(index: int, dtype: str, shape: list[int], data: bytes) -> bytes:
    """A framed record as archive.bin holds it, with any payload."""
    payload = msgpack.packb({"index": index, "dtype": dtype, "shape": shape, "data": data})
    return struct.pack("<II", len(payload), zlib.crc32(payload)) + payload


def write(folder: Path, *records: bytes) -> None:
    """archive.bin in folder holding these records."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "archive.bin").write_bytes(b"".join(records))


def good(index: int, width: int = 128, dtype: type = np.uint8) -> bytes:
    """A valid record of a (5, width) BC."""
    return encode_record(index, np.ones((5, width), dtype))


def test_a_zip_bomb_is_refused_without_being_inflated(tmp_path: Path) -> None:
    bomb = zlib.compress(bytes(512 * 2**20), 9)  # 512 MiB of zeros in about half a MiB
    write(tmp_path, good(0), record(1, "|u1", [5, 128], bomb), good(2))
    start = time.perf_counter()
    with pytest.raises(ArchiveFileError, match="does not inflate to the 640 bytes"):
        Archive(tmp_path)
    assert time.perf_counter() - start < 5.0  # inflating it all would take far longer


@pytest.mark.parametrize("shape", [[10**9], [5, 10**6], [1, 2, 3]])
def test_a_shape_beyond_the_bc_limits_is_refused(tmp_path: Path, shape: list[int]) -> None:
    write(tmp_path, good(0), record(1, "|u1", shape, zlib.compress(b"x")), good(2))
    with pytest.raises(ArchiveFileError, match="beyond the BC limits"):
        Archive(tmp_path)


@pytest.mark.parametrize(
    ("second", "why"),
    [(good(1, width=64), "BC width 64 differs from the archive's 128"),
     (good(1, dtype=np.float32), "BC dtype float32 differs from the archive's uint8")],
)  # fmt: skip
def test_records_of_two_forms_are_refused_at_open(tmp_path: Path, second: bytes, why: str) -> None:
    write(tmp_path, good(0), second, good(2))
    with pytest.raises(ArchiveFileError, match=why) as caught:
        Archive(tmp_path)
    assert "\n" not in str(caught.value) and "archive-repair" in str(caught.value)


NAN = np.array([np.nan, 1], "<f4").tobytes()


@pytest.mark.parametrize(
    ("dtype", "shape", "data", "why"),
    [("|u1", [0, 128], b"", "an empty BC of shape \\[0, 128\\]"),
     ("<f4", [2], NAN, "a float32 BC holding NaN or inf")],
)  # fmt: skip
@pytest.mark.parametrize("index", [0, 1])
def test_a_record_no_bc_may_be_is_damage_named_at_open(
    tmp_path: Path, dtype: str, shape: list[int], data: bytes, why: str, index: int
) -> None:
    """A record an older build wrote (its add checked nothing first): one line naming the
    offset, as for any other damage, not a traceback from the novelty code."""
    bad = record(index, dtype, shape, zlib.compress(data))
    write(tmp_path, *[good(i) for i in range(index)], bad)
    with pytest.raises(ArchiveFileError, match=f"damaged at byte offset .*{why}") as caught:
        Archive(tmp_path)
    assert "\n" not in str(caught.value) and "archive-repair" in str(caught.value)
