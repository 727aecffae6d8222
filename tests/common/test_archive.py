"""The archive: append-only, idempotent by index, durable, torn final records dropped,
versioned reads."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from common import wire
from common.algorithm.novelty import sequence_novelty
from common.limits import MAX_BC_DIM, MAX_BC_STEPS
from common.storage.archive import Archive, ArchiveError, ArchiveFileError


def ram_bcs(n: int, seed: int = 0) -> list[np.ndarray]:
    """n RAM-sequence BCs of different lengths."""
    rng = np.random.default_rng(seed)
    return [
        rng.integers(0, 256, (int(rng.integers(1, 12)), 128)).astype(np.uint8) for _ in range(n)
    ]


def same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(
        x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("dtype", [np.uint8, np.float32, np.float64])
def test_persisted_archive_reopens_with_the_same_contents(tmp_path: Path, dtype) -> None:
    bcs = [b.astype(dtype) for b in ram_bcs(6)]
    archive = Archive(tmp_path)
    for i, bc in enumerate(bcs):
        assert archive.add(i, bc) is True
    archive.close()
    reopened = Archive(tmp_path)
    assert len(reopened) == 6
    assert same(reopened.bcs, bcs)
    # and it keeps growing from there
    extra = ram_bcs(1, seed=9)[0].astype(dtype)
    assert reopened.add(6, extra)
    reopened.close()
    assert same(Archive(tmp_path).bcs, [*bcs, extra])


def test_add_is_idempotent_by_index(tmp_path: Path) -> None:
    bcs = ram_bcs(3)
    archive = Archive(tmp_path)
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    size = (tmp_path / "archive.bin").stat().st_size
    assert archive.add(1, bcs[1].copy()) is False
    assert archive.add(2, bcs[2]) is False
    assert len(archive) == 3
    assert (tmp_path / "archive.bin").stat().st_size == size  # nothing written
    archive.close()
    assert len(Archive(tmp_path)) == 3


def test_different_bc_at_an_existing_index_raises() -> None:
    archive = Archive()
    bcs = ram_bcs(2)
    archive.add(0, bcs[0])
    archive.add(1, bcs[1])
    with pytest.raises(ArchiveError, match="index 0 already holds a different BC"):
        archive.add(0, bcs[1])
    assert len(archive) == 2


def test_skipping_ahead_raises() -> None:
    archive = Archive()
    archive.add(0, ram_bcs(1)[0])
    with pytest.raises(ArchiveError, match="skips ahead"):
        archive.add(2, ram_bcs(1)[0])
    assert len(archive) == 1


def test_bad_dtype_and_width_raise() -> None:
    archive = Archive()
    with pytest.raises(ArchiveError, match="dtype"):
        archive.add(0, np.zeros((2, 128), dtype=np.int64))
    archive.add(0, np.zeros((2, 128), dtype=np.uint8))
    with pytest.raises(ArchiveError, match="width"):
        archive.add(1, np.zeros((2, 64), dtype=np.uint8))


@pytest.mark.parametrize(
    "shape",
    [(MAX_BC_DIM + 1,), (MAX_BC_STEPS,), (MAX_BC_STEPS, 1), (3, MAX_BC_DIM)],
    ids=["1-D-wider-than-a-row", "1-D-longest", "2-D-longest", "2-D-widest"],
)
def test_every_bc_the_wire_takes_is_archived_and_reads_back(tmp_path: Path, shape) -> None:
    bcs = [np.full(shape, i, np.float32) for i in range(2)]
    for bc in bcs:
        wire.unpack_bc(wire.pack_bc(bc))  # a BC a worker may send
    archive = Archive(tmp_path)
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    archive.close()
    assert same(Archive(tmp_path).bcs, bcs)


@pytest.mark.parametrize(
    ("bc", "message"),
    [
        (np.zeros((0, 128), np.uint8), "empty BC of shape \\[0, 128\\]"),
        (np.zeros(0, np.float32), "empty BC of shape \\[0\\]"),
        (np.zeros((2, 0), np.uint8), "empty BC"),
        (np.zeros(MAX_BC_STEPS + 1, np.float32), "beyond the BC limits"),
        (np.zeros((MAX_BC_STEPS + 1, 1), np.uint8), "beyond the BC limits"),
        (np.zeros((2, MAX_BC_DIM + 1), np.uint8), "beyond the BC limits"),
        (np.zeros((2, 2, 2), np.uint8), "beyond the BC limits"),
        (np.array([0.0, np.nan]), "NaN or inf"),
        (np.array([np.inf, 1.0], np.float32), "NaN or inf"),
    ],
)
def test_a_bc_no_record_could_hold_is_refused_before_anything_is_written(
    tmp_path: Path, bc: np.ndarray, message: str
) -> None:
    archive = Archive(tmp_path)
    with pytest.raises(ArchiveError, match=f"cannot archive an? .*{message}"):
        archive.add(0, bc)
    assert len(archive) == 0 and (tmp_path / "archive.bin").stat().st_size == 0
    good = np.ones(2, np.float32) if bc.dtype.kind == "f" else np.ones((2, 128), np.uint8)
    archive.add(0, good)  # the archive takes the next good BC at the same index
    archive.close()
    assert same(Archive(tmp_path).bcs, [good])


def filled(path: Path, n: int) -> list[np.ndarray]:
    bcs = ram_bcs(n)
    archive = Archive(path)
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    archive.close()
    return bcs


@pytest.mark.parametrize(
    "cut", [1, 7, 20, -1], ids=["1-byte", "header", "mid-payload", "last-byte"]
)
def test_torn_tail_is_dropped_and_later_appends_are_readable(
    tmp_path: Path, cut: int, caplog: pytest.LogCaptureFixture
) -> None:
    bcs = filled(tmp_path, 4)
    blob_path = tmp_path / "archive.bin"
    whole = blob_path.stat().st_size
    # Append a fifth record, then tear it: keep only `cut` bytes of it (or all but one).
    archive = Archive(tmp_path)
    archive.add(4, ram_bcs(1, seed=5)[0])
    archive.close()
    record = blob_path.stat().st_size - whole
    keep = cut if cut > 0 else record + cut
    with open(blob_path, "r+b") as f:
        f.truncate(whole + keep)
    with caplog.at_level(logging.WARNING, logger="nsres.archive"):
        reopened = Archive(tmp_path)
    assert same(reopened.bcs, bcs)
    assert "torn or corrupt tail" in caplog.text
    assert blob_path.stat().st_size == whole  # the torn bytes are cut off the file
    new = ram_bcs(1, seed=6)[0]
    assert reopened.add(4, new)
    reopened.close()
    assert same(Archive(tmp_path).bcs, [*bcs, new])


@pytest.mark.parametrize(
    "garbage", [b"\x00", b"garbage!", b"\xff" * 64, b"\x10\x00\x00\x00" + b"\x00" * 20]
)
def test_appended_garbage_is_dropped(tmp_path: Path, garbage: bytes) -> None:
    bcs = filled(tmp_path, 3)
    with open(tmp_path / "archive.bin", "ab") as f:
        f.write(garbage)
    reopened = Archive(tmp_path)
    assert same(reopened.bcs, bcs)
    new = ram_bcs(1, seed=7)[0]
    reopened.add(3, new)
    reopened.close()
    assert same(Archive(tmp_path).bcs, [*bcs, new])


def test_a_complete_final_record_that_fails_its_crc_is_damage_not_a_torn_tail(
    tmp_path: Path,
) -> None:
    # It was written whole, so it was acknowledged: refused like damage anywhere else.
    filled(tmp_path, 3)
    blob = bytearray((tmp_path / "archive.bin").read_bytes())
    blob[-5] ^= 0xFF  # flip a byte inside the last record's payload: its CRC fails
    (tmp_path / "archive.bin").write_bytes(bytes(blob))
    with pytest.raises(ArchiveFileError, match="damaged at byte offset"):
        Archive(tmp_path)
    assert (tmp_path / "archive.bin").read_bytes() == bytes(blob)  # left unchanged
    # A complete record of length 16 and 16 garbage bytes is refused the same way.
    bcs = filled(tmp_path / "other", 2)
    with open(tmp_path / "other" / "archive.bin", "ab") as f:
        f.write(b"\x10\x00\x00\x00\x00\x00\x00\x00" + b"x" * 16)
    with pytest.raises(ArchiveFileError, match="CRC mismatch"):
        Archive(tmp_path / "other")
    assert len(bcs) == 2


def test_novelty_at_a_version_ignores_later_entries() -> None:
    bcs = ram_bcs(8)
    archive = Archive()
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    queries = ram_bcs(3, seed=3)
    for version in (0, 1, 4, 8):
        knn, lid = archive.novelty(queries, 3, version)
        ref_knn, ref_lid = sequence_novelty(queries, bcs[:version], 3)
        np.testing.assert_array_equal(knn, ref_knn)
        np.testing.assert_array_equal(lid, ref_lid)
    # Later entries identical to a query would make it a duplicate (KNN 0) if counted.
    archive.add(8, queries[0])
    assert archive.novelty([queries[0]], 1)[0][0] == 0.0
    assert archive.novelty([queries[0]], 1, version=8)[0][0] > 0.0
    # default version is the whole archive
    np.testing.assert_array_equal(archive.novelty(queries, 3)[0], archive.novelty(queries, 3, 9)[0])


def test_novelty_at_a_missing_version_raises() -> None:
    archive = Archive()
    archive.add(0, ram_bcs(1)[0])
    for bad in (-1, 2):
        with pytest.raises(ArchiveError, match="version"):
            archive.novelty(ram_bcs(1), 3, bad)


def test_novelty_exclude_is_passed_through() -> None:
    bcs = ram_bcs(5)
    archive = Archive()
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    knn, _ = archive.novelty([bcs[2]], 1, exclude=[2])
    assert knn[0] == pytest.approx(sequence_novelty([bcs[2]], bcs[:2] + bcs[3:], 1)[0][0])
