"""No acknowledged BC is ever lost: damage in the middle of archive.bin stops the open and
leaves the file alone, only a torn final record is dropped (and kept aside), a failed write or
fsync is rolled back and stops the archive (``nsres archive-repair``: tests/services)."""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from common.storage.archive import Archive, ArchiveError, ArchiveFileError
from common.storage.archive_file import encode_record, read_bcs
from tests.support.archives import damage, filled, flip, ram_bcs, same


def assert_one_line_naming(err: BaseException, path: Path, offset: int) -> None:
    message = str(err)
    assert "\n" not in message and len(message) < 400, message
    assert str(path / "archive.bin") in message and f"byte offset {offset} " in message


# -- a bad record in the middle is not a torn tail ------------------------------


MIDDLE_DAMAGE = {
    "payload byte": lambda start: (start + 30, None),
    "crc byte": lambda start: (start + 5, None),
    "length grows": lambda start: (start + 3, b"\x7f"),
    "length shrinks": lambda start: (start, b"\x01\x00\x00\x00"),
    "zeroed sector": lambda start: (start, bytes(600)),
}


@pytest.mark.parametrize("how", MIDDLE_DAMAGE)
def test_damage_in_record_3_of_10_stops_the_open_and_keeps_the_file(
    tmp_path: Path, how: str
) -> None:
    _, starts = filled(tmp_path, 10)
    offset, new = MIDDLE_DAMAGE[how](starts[3])
    blob = flip(tmp_path, offset) if new is None else damage(tmp_path, offset, new)
    with pytest.raises(ArchiveFileError) as raised:
        Archive(tmp_path)
    assert_one_line_naming(raised.value, tmp_path, starts[3])
    assert "nsres archive-repair" in str(raised.value)
    assert (tmp_path / "archive.bin").read_bytes() == blob  # not truncated, not touched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["archive.bin"]


def test_a_record_out_of_place_stops_the_open(tmp_path: Path) -> None:
    _, starts = filled(tmp_path, 4)
    blob = (tmp_path / "archive.bin").read_bytes()
    # A second copy of record 1 after it (what a retried add after a failed fsync used to
    # leave behind), then records 2 and 3.
    twice = blob[: starts[2]] + blob[starts[1] : starts[2]] + blob[starts[2] :]
    (tmp_path / "archive.bin").write_bytes(twice)
    with pytest.raises(ArchiveFileError, match="index 1 where 2 belongs") as raised:
        Archive(tmp_path)
    assert_one_line_naming(raised.value, tmp_path, starts[2])
    assert (tmp_path / "archive.bin").read_bytes() == twice


def test_a_valid_record_of_a_dtype_no_bc_has_stops_the_open(tmp_path: Path) -> None:
    # The file's reader keeps to the wire's BC dtypes too: a CRC-valid int64 record (one
    # add() would refuse) is damage, not a BC.
    filled(tmp_path, 2)
    file = tmp_path / "archive.bin"
    end = file.stat().st_size
    file.write_bytes(file.read_bytes() + encode_record(2, np.zeros((3, 128), np.int64)))
    blob = file.read_bytes()
    with pytest.raises(ArchiveFileError, match="does not decode") as raised:
        Archive(tmp_path)
    assert_one_line_naming(raised.value, tmp_path, end)
    assert file.read_bytes() == blob


def test_the_error_is_an_archive_error_and_an_os_error() -> None:
    # The archive service reports an OSError at start in one line and exits 1.
    assert issubclass(ArchiveFileError, ArchiveError) and issubclass(ArchiveFileError, OSError)
    assert str(ArchiveFileError("archive x is damaged")) == "archive x is damaged"


@pytest.mark.parametrize("keep", [3, 40, -1], ids=["in-header", "mid-payload", "last-byte"])
def test_a_torn_final_record_is_dropped_and_its_bytes_kept_aside(
    tmp_path: Path, keep: int, caplog: pytest.LogCaptureFixture
) -> None:
    bcs, starts = filled(tmp_path, 5)
    blob = (tmp_path / "archive.bin").read_bytes()
    cut = starts[4] + keep if keep > 0 else len(blob) + keep
    (tmp_path / "archive.bin").write_bytes(blob[:cut])
    with caplog.at_level(logging.WARNING, logger="nsres.archive"):
        reopened = Archive(tmp_path)
    assert same(reopened.bcs, bcs[:4])
    aside = tmp_path / f"archive.bin.torn-{starts[4]}"
    assert aside.read_bytes() == blob[starts[4] : cut]
    assert aside.name in caplog.text
    reopened.close()


def test_a_bad_crc_in_the_complete_final_record_is_damage(tmp_path: Path) -> None:
    _, starts = filled(tmp_path, 5)
    blob = flip(tmp_path, starts[4] + 30)
    with pytest.raises(ArchiveFileError, match=f"damaged at byte offset {starts[4]}"):
        Archive(tmp_path)
    assert (tmp_path / "archive.bin").read_bytes() == blob


def test_a_final_record_cut_short_or_ending_in_unwritten_blocks_counts_as_torn(
    tmp_path: Path,
) -> None:
    bcs, _ = filled(tmp_path, 5)
    blob = (tmp_path / "archive.bin").read_bytes()
    (tmp_path / "archive.bin").write_bytes(blob[:-3])  # cut short: never acknowledged
    assert same(Archive(tmp_path).bcs, bcs[:4])
    zeroed = blob[: len(blob) - 40] + bytes(40)  # its last bytes never reached the disk
    (tmp_path / "archive.bin").write_bytes(zeroed)
    assert same(Archive(tmp_path).bcs, bcs[:4])


def test_a_zero_filled_tail_counts_as_torn(tmp_path: Path) -> None:
    bcs, _ = filled(tmp_path, 3)
    with open(tmp_path / "archive.bin", "ab") as f:
        f.write(bytes(4096))  # a crash after the size grew but before the data landed
    assert same(Archive(tmp_path).bcs, bcs)


# -- read only: what an analysis reads of a run's archive ----------------------------


def test_the_read_only_reader_gives_every_bc_and_leaves_a_torn_tail_where_it_is(
    tmp_path: Path,
) -> None:
    """An analysis of a live run read its archive with Archive, which cut off the tail the
    archive service was appending (and opened the file for writing)."""
    bcs, starts = filled(tmp_path, 5)
    file = tmp_path / "archive.bin"
    assert same(read_bcs(file), bcs)
    torn = file.read_bytes()[: starts[4] + 40]  # record 4 half written
    file.write_bytes(torn)
    assert same(read_bcs(file), bcs[:4])
    assert file.read_bytes() == torn and sorted(p.name for p in tmp_path.iterdir()) == [
        "archive.bin"
    ]  # nothing cut, nothing set aside


def test_the_read_only_reader_refuses_a_file_of_other_bytes_and_reads_a_torn_first_record(
    tmp_path: Path,
) -> None:
    """500 random bytes read as an empty archive (a blank maze panel), where archive-repair
    says they are no archive; a first record cut short (a live archive's first append, or
    the zeros a crash leaves) is an archive with nothing in it yet."""
    file = tmp_path / "archive.bin"
    blob = np.random.default_rng(0).bytes(500)
    file.write_bytes(blob)
    with pytest.raises(ArchiveError) as raised:
        read_bcs(file)
    assert str(raised.value) == (
        f"{file}: not one archive record in its 500 bytes, so it is not an nsres archive file;"
        " the file is left unchanged"
    )
    assert file.read_bytes() == blob
    first = encode_record(0, ram_bcs(1)[0])
    for torn in (first[:5], first[:8], first[:12], first[:-3], bytes(4096)):
        file.write_bytes(torn)
        assert read_bcs(file) == [], len(torn)


@pytest.mark.parametrize("how", MIDDLE_DAMAGE)
def test_the_read_only_reader_names_damage_elsewhere(tmp_path: Path, how: str) -> None:
    _, starts = filled(tmp_path, 10)
    offset, new = MIDDLE_DAMAGE[how](starts[3])
    blob = flip(tmp_path, offset) if new is None else damage(tmp_path, offset, new)
    with pytest.raises(ArchiveError) as raised:
        read_bcs(tmp_path / "archive.bin")
    assert_one_line_naming(raised.value, tmp_path, starts[3])
    assert "nsres archive-repair" in str(raised.value)
    assert (tmp_path / "archive.bin").read_bytes() == blob


# -- a failed write or fsync is rolled back and stops the archive ------------------


def reload_holds(path: Path, acked: dict[int, np.ndarray]) -> Archive:
    """Reopen the archive and check every acknowledged BC is in it, in its place."""
    reopened = Archive(path)
    assert len(reopened) >= len(acked)
    for index, bc in acked.items():
        np.testing.assert_array_equal(reopened.bcs[index], bc)
    return reopened


def fail_once(monkeypatch: pytest.MonkeyPatch, archive: Archive, name: str, fail) -> None:
    """Make os.<name> on the archive's file call fail(real, *args) once, then behave."""
    real = getattr(os, name)
    done = []

    def patched(fd: int, *args):
        if fd == archive._fd and not done:
            done.append(True)
            return fail(real, fd, *args)
        return real(fd, *args)

    monkeypatch.setattr(os, name, patched)


def half_then_enospc(real, fd: int, data) -> int:
    real(fd, bytes(data[: len(data) // 2]))
    raise OSError(errno.ENOSPC, "No space left on device")


def eio(real, fd: int) -> None:
    raise OSError(errno.EIO, "Input/output error")


@pytest.mark.parametrize(
    "name, fail", [("write", half_then_enospc), ("fsync", eio)], ids=["write", "fsync"]
)
def test_a_failed_write_or_fsync_loses_no_acknowledged_bc(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, fail
) -> None:
    bcs = ram_bcs(9)
    archive, acked = Archive(tmp_path), {}
    for i in range(6):
        assert archive.add(i, bcs[i])
        acked[i] = bcs[i]
    size = (tmp_path / "archive.bin").stat().st_size
    fail_once(monkeypatch, archive, name, fail)
    with pytest.raises(ArchiveFileError, match=f"the {name} of record 6 failed") as raised:
        archive.add(6, bcs[6])
    assert "not acknowledged" in str(raised.value) and "\n" not in str(raised.value)
    assert (tmp_path / "archive.bin").stat().st_size == size  # cut back at once
    # The retry, and anything later, is refused: the reviewer's run acknowledged these and
    # lost the last one on reload (write), or wrote a duplicate and lost two (fsync).
    for _retry in range(2):
        with pytest.raises(ArchiveFileError, match="no more adds are taken"):
            archive.add(6, bcs[6])
    assert archive.add(5, bcs[5]) is False  # a durable record is still acknowledged again
    assert len(archive) == 6 and archive.novelty([bcs[0]], 1)[0][0] == 0.0  # still answers
    archive.close()
    monkeypatch.undo()
    restarted = reload_holds(tmp_path, acked)
    assert len(restarted) == 6
    for i in (6, 7, 8):
        assert restarted.add(i, bcs[i])
        acked[i] = bcs[i]
    restarted.close()
    assert len(reload_holds(tmp_path, acked)) == 9


def test_when_the_rollback_fails_too_the_reopen_still_holds_every_acknowledged_bc(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bcs = ram_bcs(5)
    archive = Archive(tmp_path)
    acked = {i: bcs[i] for i in range(3) if archive.add(i, bcs[i])}
    fail_once(monkeypatch, archive, "write", half_then_enospc)
    fail_once_truncate = []

    def no_truncate(fd: int, length: int) -> None:
        fail_once_truncate.append(length)
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "ftruncate", no_truncate)
    with pytest.raises(ArchiveFileError, match="could not be cut back"):
        archive.add(3, bcs[3])
    archive.close()
    monkeypatch.undo()
    restarted = reload_holds(tmp_path, acked)  # the half record is a torn tail
    assert len(restarted) == 3
    restarted.close()


def test_short_writes_are_completed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = os.write
    monkeypatch.setattr(os, "write", lambda fd, data: real(fd, bytes(data[:7])))
    bcs = ram_bcs(3)
    archive = Archive(tmp_path)
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    archive.close()
    monkeypatch.undo()
    assert same(Archive(tmp_path).bcs, bcs)


# -- the folder is fsynced once archive.bin exists --------------------------------


def test_opening_fsyncs_the_new_folders_and_the_file_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events: list[tuple[str, bool]] = []
    real = os.fsync
    where = tmp_path / "runs" / "archive"

    def fsync(fd: int) -> None:
        events.append((os.readlink(f"/proc/self/fd/{fd}"), (where / "archive.bin").exists()))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    archive = Archive(where)
    archive.add(0, ram_bcs(1)[0])
    archive.close()
    assert events == [
        (str(tmp_path), False),  # runs/ was created in tmp_path
        (str(tmp_path / "runs"), False),  # archive/ in runs/
        (str(where), True),  # archive.bin in archive/, before any add is acknowledged
        (str(where / "archive.bin"), True),  # the record
    ]
