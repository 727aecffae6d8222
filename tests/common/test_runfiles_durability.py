"""metrics.csv survives a crash at any point of a truncation, and new names are fsynced."""

from __future__ import annotations

import contextlib
import os
import resource
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.storage.runfiles import RunFiles, fsync_dir, make_dirs, replace_durably


class Crash(Exception):
    """Stands for the process dying at this point."""


def rows(n: int) -> list[dict[str, object]]:
    return [{"generation": g, "return_mean": g + 0.5, "wall_s": 1.0} for g in range(n)]


@pytest.fixture
def run_with_five_generations(tmp_path: Path) -> RunFiles:
    files = RunFiles(tmp_path)
    for row in rows(5):
        files.append_metrics(row)
    return files


def spy_fsyncs(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str]]:
    """Record every fsync (by path) and rename, in order."""
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src: str | Path, dst: str | Path) -> None:
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return events


@pytest.mark.parametrize("where", ["writing the new file", "before the rename"])
def test_a_crash_while_truncating_keeps_the_whole_old_history(
    run_with_five_generations: RunFiles, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    files = run_with_five_generations
    before = files.metrics_path.read_bytes()

    def crash(*_args: object) -> None:
        raise Crash(where)

    # The old code unlinked metrics.csv and appended the kept rows one by one, so dying in
    # its first fsync left one row of five.
    monkeypatch.setattr(os, "fsync" if where == "writing the new file" else "replace", crash)
    with pytest.raises(Crash):
        files.truncate_metrics(3)
    monkeypatch.undo()
    assert files.metrics_path.read_bytes() == before
    assert [int(r["generation"]) for r in files.read_metrics()] == [0, 1, 2, 3, 4]


def test_truncation_keeps_earlier_rows_and_renames_a_fsynced_file(
    run_with_five_generations: RunFiles, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = run_with_five_generations
    events = spy_fsyncs(monkeypatch)
    files.truncate_metrics(3)
    tmp = str(files.metrics_path) + ".tmp"
    assert events == [
        ("fsync", tmp),
        ("replace", str(files.metrics_path)),
        ("fsync", str(files.root)),
    ]
    assert [int(r["generation"]) for r in files.read_metrics()] == [0, 1, 2]
    assert files.read_metrics()[1]["return_mean"] == "1.5"
    assert not Path(tmp).exists()
    files.append_metrics(rows(4)[3])  # appending goes on after the header, not a second one
    assert [int(r["generation"]) for r in files.read_metrics()] == [0, 1, 2, 3]
    assert files.metrics_path.read_text().count("generation") == 1


def test_truncating_to_nothing_leaves_a_header_and_no_run(tmp_path: Path) -> None:
    files = RunFiles(tmp_path)
    files.append_metrics(rows(1)[0])
    files.truncate_metrics(0)
    assert files.read_metrics() == [] and not files.holds_run()
    files.append_metrics(rows(1)[0])
    assert len(files.read_metrics()) == 1


def test_creating_metrics_csv_fsyncs_the_run_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = RunFiles(tmp_path)
    events = spy_fsyncs(monkeypatch)
    files.append_metrics(rows(1)[0])
    assert events == [("fsync", str(files.metrics_path)), ("fsync", str(tmp_path))]
    events.clear()
    files.append_metrics(rows(2)[1])
    assert events == [("fsync", str(files.metrics_path))]  # the name exists already


def test_make_dirs_fsyncs_the_parent_of_each_new_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events = spy_fsyncs(monkeypatch)
    make_dirs(tmp_path / "a" / "b")
    assert events == [("fsync", str(tmp_path)), ("fsync", str(tmp_path / "a"))]
    events.clear()
    make_dirs(tmp_path / "a" / "b")
    assert events == []


def test_replace_durably_and_fsync_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "new").write_text("new")
    (tmp_path / "old").write_text("old")
    events = spy_fsyncs(monkeypatch)
    replace_durably(tmp_path / "new", tmp_path / "old")
    assert events == [("replace", str(tmp_path / "old")), ("fsync", str(tmp_path))]
    assert (tmp_path / "old").read_text() == "new"
    fsync_dir(tmp_path)  # a plain folder fsyncs fine


@pytest.mark.parametrize("torn", ["5,", "1", "5,5.5,0.1,1"])
def test_a_last_line_a_crash_cut_short_is_left_out_and_a_resume_drops_it(
    run_with_five_generations: RunFiles, torn: str, caplog: pytest.LogCaptureFixture
) -> None:
    """Every written row ends its line; "1" is generation 12's row cut after one digit,
    which would otherwise be read as a second generation 1."""
    files = run_with_five_generations
    with open(files.metrics_path, "a", newline="") as f:
        f.write(torn)
    assert [r["generation"] for r in files.read_metrics()] == ["0", "1", "2", "3", "4"]
    assert "its last line is cut short" in caplog.text
    files.truncate_metrics(5)
    assert files.metrics_path.read_text().endswith("\n")
    assert len(files.read_metrics()) == 5


@contextlib.contextmanager
def files_at_most(size: int) -> Iterator[None]:
    """A write that would make any file of this process larger than size fails (EFBIG), as
    on a full disk (Python ignores the SIGXFSZ that comes with it)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


def test_a_failed_rewrite_of_config_toml_leaves_it_whole(tmp_path: Path) -> None:
    """It was rewritten in place: a write cut short (a full disk, an interrupt) left it torn
    or empty, and the next --resume was refused."""
    from common.config import ConfigError, load_config

    files, config = RunFiles(tmp_path / "r1"), load_config("quickstart")
    files.create(config)
    before = files.config_path.read_bytes()
    longer = config.replace(**{"run.generations": config.run.generations + 1})
    with files_at_most(len(before) // 2), pytest.raises(ConfigError, match="cannot write"):
        files.create(longer, resume=True)
    assert files.config_path.read_bytes() == before
    assert files.load_config() == config
    assert sorted(p.name for p in files.root.iterdir() if p.is_file()) == ["config.toml"]


def test_config_toml_is_written_anew_only_when_it_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from common.config import load_config

    files, config = RunFiles(tmp_path / "r1"), load_config("quickstart")
    files.create(config)
    events = spy_fsyncs(monkeypatch)
    files.create(config, resume=True)
    assert ("replace", str(files.config_path)) not in events
    files.create(config.replace(**{"run.generations": config.run.generations + 1}), resume=True)
    assert events[-3:] == [
        ("fsync", str(files.config_path) + ".tmp"),
        ("replace", str(files.config_path)),
        ("fsync", str(files.root)),
    ]
    assert files.load_config().run.generations == config.run.generations + 1
