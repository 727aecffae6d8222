"""``common.storage.runlock``: one run at a time in a run folder."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from common.storage.runlock import LOCK_NAME, RUN_LOCK_ENV, RunInUse, held_lock, run_lock


def test_a_second_holder_is_refused_naming_the_first_and_the_lock_ends_with_the_block(
    tmp_path: Path,
) -> None:
    root = tmp_path / "r"
    with (
        run_lock(root, "r"),
        pytest.raises(
            RunInUse,
            match=rf"'r': {root} is in use by another nsres"
            rf" \(pid {os.getpid()} on {socket.gethostname()}\)",
        ),
        run_lock(root, "r"),
    ):
        pass
    with run_lock(root, "r"):  # free again
        pass


def test_an_inherited_lock_is_held_already_and_a_fresh_open_is_not(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "r"
    with run_lock(root, "r") as fd:
        handed = os.dup(fd)  # what a child gets: the same open file
        monkeypatch.setenv(RUN_LOCK_ENV, str(handed))
        assert held_lock(root) == handed
        with run_lock(root, "r", held_lock(root)):
            pass
        with pytest.raises(RunInUse), run_lock(root, "r"):
            pass


def test_an_inherited_descriptor_of_another_file_is_not_the_lock(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = os.open(tmp_path / "other", os.O_RDWR | os.O_CREAT)
    monkeypatch.setenv(RUN_LOCK_ENV, str(other))
    assert held_lock(tmp_path / "r") is None
    monkeypatch.setenv(RUN_LOCK_ENV, "not a number")
    assert held_lock(tmp_path / "r") is None
    os.close(other)


def test_a_folder_made_for_the_lock_is_removed_when_the_block_fails_at_once(
    tmp_path: Path,
) -> None:
    root = tmp_path / "new"
    with pytest.raises(ValueError), run_lock(root, "new"):
        assert (root / LOCK_NAME).is_file()
        raise ValueError("the check before the run failed")
    assert not root.exists()
    root.mkdir()
    (root / "metrics.csv").write_text("kept\n")
    with pytest.raises(ValueError), run_lock(root, "new"):
        raise ValueError("a folder that was there stays")
    assert (root / "metrics.csv").read_text() == "kept\n"


def test_an_unwritable_out_dir_is_a_config_error_naming_it() -> None:
    from common.config import ConfigError

    with (
        pytest.raises(ConfigError, match=r"run\.out_dir: cannot write the run folder /proc/x/r"),
        run_lock("/proc/x/r", "r"),
    ):
        pass


def test_a_filesystem_without_locks_is_warned_of_and_the_run_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import errno
    import fcntl

    def no_locks(fd: int, operation: int) -> None:
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with run_lock(tmp_path / "r", "r"):
        pass
    assert "cannot be locked (No locks available)" in caplog.text


def test_an_out_dir_that_is_a_file_is_named(tmp_path: Path) -> None:
    from common.config import ConfigError

    (tmp_path / "afile").write_text("")
    with (
        pytest.raises(
            ConfigError, match=rf"cannot make the run folder .*: {tmp_path}/afile is a file"
        ),
        run_lock(tmp_path / "afile" / "sub" / "r", "r"),
    ):
        pass
