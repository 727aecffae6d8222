"""``nsres archive-repair`` on damaged archive.bin files, in this process: it keeps the good
records and the damaged file, drops a second copy, changes nothing on a dry run, refuses a
file a live archive holds, and warns when the checkpoint needs BCs that are lost."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from common.config import Config
from common.storage.archive import Archive, ArchiveFileError
from common.storage.archive_file import try_lock
from services.cli import main as nsres
from tests.support.archives import filled, flip, same


def repair(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = nsres(["archive-repair", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_repair_keeps_the_good_records_and_the_damaged_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    bcs, starts = filled(run / "archive", 10)
    damaged = flip(run / "archive", starts[3] + 30)
    code, out, _ = repair(capsys, str(run))
    assert code == 0, out
    assert "3 good records (indices 0-2) are kept" in out
    assert f"dropped: bytes {starts[3]}-{starts[4] - 1}" in out  # record 3 itself
    assert "6 records from index 4 on, which follow the lost record 3" in out
    asides = list((run / "archive").glob("archive.bin.damaged-*"))
    assert len(asides) == 1 and asides[0].read_bytes() == damaged
    assert str(asides[0]) in out
    repaired = Archive(run / "archive")
    assert same(repaired.bcs, bcs[:3])
    assert repaired.add(3, bcs[3])  # and it grows again from there
    repaired.close()
    code, out, _ = repair(capsys, str(run / "archive" / "archive.bin"))
    assert code == 0 and "is intact: nothing to repair" in out


def test_repair_drops_a_second_copy_and_keeps_everything_else(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bcs, starts = filled(tmp_path, 4)
    blob = (tmp_path / "archive.bin").read_bytes()
    twice = blob[: starts[2]] + blob[starts[1] : starts[2]] + blob[starts[2] :]
    (tmp_path / "archive.bin").write_bytes(twice)
    code, out, _ = repair(capsys, str(tmp_path))
    assert code == 0 and "a second copy of record 1" in out
    assert same(Archive(tmp_path).bcs, bcs)


def test_repair_dry_run_changes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, starts = filled(tmp_path, 6)
    damaged = flip(tmp_path, starts[2] + 5)
    code, out, _ = repair(capsys, str(tmp_path), "--dry-run")
    assert code == 0 and "dry run: nothing was changed" in out and "dropped: bytes" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["archive.bin"]
    assert (tmp_path / "archive.bin").read_bytes() == damaged


def test_repair_refuses_a_file_held_by_a_live_archive_and_vice_versa(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    filled(tmp_path, 2)
    live = Archive(tmp_path)
    code, _, err = repair(capsys, str(tmp_path))
    assert code == 2 and "open in a running archive service; stop it first" in err
    live.close()
    fd = os.open(tmp_path / "archive.bin", os.O_RDONLY)
    assert try_lock(fd, exclusive=True)  # a repair in progress
    with pytest.raises(ArchiveFileError, match="locked by a running nsres archive-repair"):
        Archive(tmp_path)
    os.close(fd)


@pytest.mark.parametrize("make", ["missing", "empty folder"])
def test_repair_of_a_path_without_an_archive_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: str
) -> None:
    target = tmp_path / "nothing"
    if make == "empty folder":
        target.mkdir()
    code, out, err = repair(capsys, str(target))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.startswith(f"nsres archive-repair: {target}:")


def checkpointed_with_a_damaged_archive(tmp_path: Path, config: Config) -> Path:
    """A run folder whose latest.pt was taken with 6 BCs, of which the 5th is now damaged."""
    import dataclasses

    from common.algorithm.strategy import init
    from common.storage.checkpoint import save_checkpoint

    run = tmp_path / "run"
    _, starts = filled(run / "archive", 6)
    state = init(config, [np.zeros(3, np.float32)] * 2, 3)
    (run / "checkpoints").mkdir()
    save_checkpoint(run / "checkpoints" / "latest.pt", dataclasses.replace(state, archive_size=6))
    flip(run / "archive", starts[4] + 30)
    return run


def test_repair_warns_when_the_checkpoint_needs_lost_bcs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cartpole_config
) -> None:
    run = checkpointed_with_a_damaged_archive(tmp_path, cartpole_config())
    code, out, _ = repair(capsys, str(run))
    assert code == 0
    assert "taken with 6 BCs in the archive and only 4 are in it" in out


@pytest.mark.parametrize("dry_run", [[], ["--dry-run"]])
def test_repair_refuses_a_file_that_is_no_archive_and_changes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], dry_run: list[str]
) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("lab notes\n")
    code, out, err = repair(capsys, str(notes), *dry_run)
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "not one archive record in its 10 bytes" in err
    assert notes.read_text() == "lab notes\n" and sorted(tmp_path.iterdir()) == [notes]


def test_an_empty_archive_that_the_checkpoint_needs_bcs_from_is_not_just_intact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cartpole_config
) -> None:
    import dataclasses

    from common.algorithm.strategy import init
    from common.storage.checkpoint import save_checkpoint

    run = tmp_path / "run"
    (run / "archive").mkdir(parents=True)
    (run / "archive" / "archive.bin").write_bytes(b"")
    state = init(cartpole_config(), [np.zeros(3, np.float32)] * 2, 3)
    (run / "checkpoints").mkdir()
    save_checkpoint(run / "checkpoints" / "latest.pt", dataclasses.replace(state, archive_size=4))
    code, out, _ = repair(capsys, str(run))
    assert code == 0 and "is intact: nothing to repair" in out
    assert "taken with 4 BCs in the archive and only 0 are in it" in out


@pytest.mark.parametrize("dry_run", [[], ["--dry-run"]])
def test_the_checkpoint_warning_comes_on_a_dry_run_and_for_a_path_relative_to_archive(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    cartpole_config,
    monkeypatch: pytest.MonkeyPatch,
    dry_run: list[str],
) -> None:
    """`cd runs/R/archive && nsres archive-repair archive.bin` looked for ./checkpoints (in
    archive/) and said nothing of the checkpoint a repair leaves unresumable; nor did a dry
    run, which is where one decides."""
    run = checkpointed_with_a_damaged_archive(tmp_path, cartpole_config())
    monkeypatch.chdir(run / "archive")
    code, out, _ = repair(capsys, "archive.bin", *dry_run)
    assert code == 0, out
    latest = run / "checkpoints" / "latest.pt"
    held = "a repair would keep only 4" if dry_run else "only 4 are in it"
    assert f"warning: {latest} was taken with 6 BCs in the archive and {held}," in out
