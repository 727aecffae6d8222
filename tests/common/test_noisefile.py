"""The noise table file (common.storage.noisefile): the same values as a table drawn in memory,
one copy in the page cache for every process that maps it, and a table in memory, with a
warning, whenever the folder cannot hold it."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.algorithm.noise import NoiseTable, noise_values
from common.storage import noisefile
from common.storage.noisefile import KEEP_FILES, cache_folder, drawn, noise_table

CHUNK = 4096
"""The pieces the tests draw and compare in (noisefile.CHUNK, made small)."""

SIZE = 3 * CHUNK + 17
"""A table of several pieces, the last one short."""


@pytest.fixture(autouse=True)
def small_pieces(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tables drawn, written and checked CHUNK values at a time."""
    monkeypatch.setattr(noisefile, "CHUNK", CHUNK)


@pytest.mark.parametrize("size", [1, CHUNK - 1, CHUNK, CHUNK + 1, SIZE])
def test_drawn_in_pieces_are_the_same_bits(size: int) -> None:
    pieces = list(drawn(5, size))
    assert [p.size for p in pieces[:-1]] == [CHUNK] * (len(pieces) - 1)
    assert same_bits(np.concatenate(pieces), noise_values(5, size))


def test_drawn_in_pieces_at_the_presets_size_are_the_same_bits(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(noisefile, "CHUNK", 2**20)  # the module's own
    whole = noise_values(123, 2**25)  # strategy.noise_seed and noise_table_size's defaults
    start = 0
    for piece in drawn(123, 2**25):
        assert same_bits(piece, whole[start : start + piece.size])
        start += piece.size
    assert start == 2**25


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two float32 arrays are bit for bit the same."""
    return a.shape == b.shape and bool(np.array_equal(a.view(np.uint32), b.view(np.uint32)))


def mapped_from(table: NoiseTable) -> Path | None:
    """The file this process maps the table's values from (/proc/self/maps), if any."""
    address = table.table.ctypes.data
    for line in Path("/proc/self/maps").read_text().splitlines():
        fields = line.split(maxsplit=5)  # address perms offset dev inode [path]
        start, stop = (int(x, 16) for x in fields[0].split("-"))
        if start <= address < stop and len(fields) == 6 and fields[5].startswith("/"):
            return Path(fields[5].strip())
    return None


def test_the_mapped_table_is_the_drawn_one_from_its_file(tmp_path: Path) -> None:
    table = noise_table(7, SIZE, tmp_path)
    assert same_bits(table.table, NoiseTable(7, SIZE).table)
    assert (table.seed, table.size) == (7, SIZE)
    assert mapped_from(table) == tmp_path / f"noise-7-{SIZE}.f32"
    assert not table.table.flags.writeable
    assert same_bits(table.get(SIZE - 100, 100), noise_values(7, SIZE)[-100:])


def test_a_second_table_of_the_seed_maps_the_same_file_and_writes_nothing(tmp_path: Path) -> None:
    first = noise_table(7, SIZE, tmp_path)
    path = tmp_path / f"noise-7-{SIZE}.f32"
    inode = path.stat().st_ino
    second = noise_table(7, SIZE, tmp_path)
    assert path.stat().st_ino == inode
    assert mapped_from(second) == mapped_from(first) == path
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock", path.name]


def test_another_seed_or_size_is_another_file(tmp_path: Path) -> None:
    a, b, c = (
        noise_table(7, SIZE, tmp_path),
        noise_table(8, SIZE, tmp_path),
        noise_table(7, 2048, tmp_path),
    )
    assert not same_bits(a.table[:2048], b.table[:2048])
    assert same_bits(a.table[:2048], c.table)  # a shorter table of a seed is its prefix
    assert len(list(tmp_path.glob("noise-*.f32"))) == 3


@pytest.mark.parametrize(
    "spoil",
    [
        pytest.param(lambda v: v[:-1], id="a value short"),
        pytest.param(lambda v: np.concatenate([v, v[:1]]), id="a value long"),
        pytest.param(lambda v: noise_values(8, v.size), id="another seed"),
        pytest.param(lambda v: np.concatenate([v[:5], -v[5:6], v[6:]]), id="a sign flipped"),
        pytest.param(lambda v: np.concatenate([v[:-3], v[-2:-1], v[-2:]]), id="a last value"),
    ],
)
def test_a_wrong_file_is_written_again_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, spoil: object
) -> None:
    path = tmp_path / f"noise-7-{SIZE}.f32"
    spoil(noise_values(7, SIZE)).astype(np.float32).tofile(path)  # type: ignore[operator]
    with caplog.at_level(logging.WARNING, "nsres.noise"):
        table = noise_table(7, SIZE, tmp_path)
    assert same_bits(table.table, NoiseTable(7, SIZE).table)
    assert path.stat().st_size == 4 * SIZE
    assert [r for r in caplog.records if str(path) in r.getMessage()]


def test_an_unusable_folder_gives_the_table_in_memory_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with caplog.at_level(logging.WARNING, "nsres.noise"):
        table = noise_table(7, SIZE, blocker / "cache")
    assert same_bits(table.table, NoiseTable(7, SIZE).table)
    assert mapped_from(table) is None
    assert "drawing it in memory" in caplog.text and str(blocker) in caplog.text


def test_a_failed_write_leaves_no_file_and_keeps_the_table(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = noisefile.drawn

    def full(seed: int, size: int) -> Iterator[np.ndarray]:  # the disk fills after a piece
        pieces = real(seed, size)
        yield next(pieces)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(noisefile, "drawn", full)
    with caplog.at_level(logging.WARNING, "nsres.noise"):
        table = noise_table(7, SIZE, tmp_path)
    assert same_bits(table.table, NoiseTable(7, SIZE).table)
    assert "No space left on device" in caplog.text
    assert not list(tmp_path.glob("*noise-*"))


def test_a_write_cut_short_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def cut(path: object) -> None:
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "fsync", cut)
    table = noise_table(7, SIZE, tmp_path)
    assert same_bits(table.table, NoiseTable(7, SIZE).table)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock"]


def test_a_killed_writers_temporary_file_goes_once_it_is_old(tmp_path: Path) -> None:
    old, new = tmp_path / ".noise-1-1024.f32.99.1.tmp", tmp_path / ".noise-2-1024.f32.98.1.tmp"
    for tmp in (old, new):
        tmp.write_bytes(b"cut short")
    os.utime(old, (0, 0))
    noise_table(7, SIZE, tmp_path)
    assert not old.exists() and new.exists()  # the new one may be a live writer's


def test_a_read_only_folder_still_serves_the_file_it_holds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    noise_table(7, SIZE, tmp_path)

    def read_only(*args: object, **kwargs: object) -> None:  # (root ignores chmod 555)
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(noisefile, "_locked", read_only)
    monkeypatch.setattr(os, "utime", read_only)
    table = noise_table(7, SIZE, tmp_path)
    assert mapped_from(table) == tmp_path / f"noise-7-{SIZE}.f32"
    monkeypatch.undo()
    monkeypatch.setattr(noisefile, "_locked", read_only)
    assert mapped_from(noise_table(8, SIZE, tmp_path)) is None  # one it lacks: in memory


def test_the_folder_keeps_the_tables_used_last(tmp_path: Path) -> None:
    for seed in range(KEEP_FILES + 3):
        noise_table(seed, 1024, tmp_path)
        os.utime(tmp_path / f"noise-{seed}-1024.f32", (seed, seed))  # in order of use
    noise_table(0, 1024, tmp_path)  # used again: the newest
    kept = sorted(int(p.name.split("-")[1]) for p in tmp_path.glob("noise-*.f32"))
    assert len(kept) == KEEP_FILES and 0 in kept
    assert kept == [0, *range(KEEP_FILES + 3 - (KEEP_FILES - 1), KEEP_FILES + 3)]


def test_the_folder_keeps_no_more_bytes_than_its_bound(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(noisefile, "KEEP_BYTES", 3 * 4 * 1024)  # three tables of 1,024
    for seed in range(5):
        noise_table(seed, 1024, tmp_path)
        os.utime(tmp_path / f"noise-{seed}-1024.f32", (seed, seed))
    noise_table(9, 4096, tmp_path)  # the newest, four times the size, is kept whole
    kept = sorted(p.name for p in tmp_path.glob("noise-*.f32"))
    assert kept == ["noise-2-1024.f32", "noise-3-1024.f32", "noise-4-1024.f32", "noise-9-4096.f32"]


def test_a_removed_file_leaves_its_mapping_whole(tmp_path: Path) -> None:
    table = noise_table(7, SIZE, tmp_path)
    (tmp_path / f"noise-7-{SIZE}.f32").unlink()
    assert same_bits(table.table, noise_values(7, SIZE))


def test_tables_asked_for_at_once_are_drawn_and_written_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    draws: list[int] = []
    real = noisefile._write

    def counted(path: Path, seed: int, size: int) -> None:
        draws.append(seed)
        real(path, seed, size)

    monkeypatch.setattr(noisefile, "_write", counted)
    tables: list[NoiseTable] = []
    starters = [
        threading.Thread(target=lambda: tables.append(noise_table(7, SIZE, tmp_path)))
        for _ in range(4)
    ]
    for thread in starters:
        thread.start()
    for thread in starters:
        thread.join()
    assert draws == [7]
    assert len(tables) == 4 and all(same_bits(t.table, tables[0].table) for t in tables)


def test_no_cache_draws_in_memory(tmp_path: Path) -> None:
    table = noise_table(7, SIZE, None)
    assert mapped_from(table) is None and table.table.flags.owndata


@pytest.mark.parametrize(
    ("value", "env", "want"),
    [
        ("off", {}, None),
        (" OFF ", {}, None),
        ("/x/y", {}, Path("/x/y")),
        ("", {"XDG_CACHE_HOME": "/c"}, Path("/c/nsres")),
        ("", {"HOME": "/h"}, Path("/h/.cache/nsres")),
        (None, {"NSRES_NOISE_CACHE": "/e"}, Path("/e")),
        (None, {"NSRES_NOISE_CACHE": "off"}, None),
    ],
)
def test_cache_folder(
    value: str | None, env: dict[str, str], want: Path | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in ("NSRES_NOISE_CACHE", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    for name, setting in env.items():
        monkeypatch.setenv(name, setting)
    assert cache_folder(value) == want


def test_values_of_another_shape_are_refused() -> None:
    with pytest.raises(ValueError, match="float32"):
        NoiseTable(7, 10, np.zeros(10, dtype=np.float64))
    with pytest.raises(ValueError, match=r"\(11,\)"):
        NoiseTable(7, 11, np.zeros(10, dtype=np.float32))


@pytest.mark.parametrize("cache", [None, "folder"])
def test_an_empty_table_is_refused_and_writes_nothing(tmp_path: Path, cache: str | None) -> None:
    folder = None if cache is None else tmp_path / cache
    with pytest.raises(ValueError, match="noise table size must be >= 1, got 0"):
        noise_table(3, 0, folder)
    assert list(tmp_path.iterdir()) == []
