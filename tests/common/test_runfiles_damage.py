"""A run folder's files damaged after nsres wrote them: each damage is one RunFolderError that
names the file and the line (and the column of a bad cell), and nothing is rewritten.

metrics.csv rows are appended generation after generation, and a resume truncates before it
plays a generation again: a row that repeats, skips or garbles its generation, or that is
not as wide as the header, is damage (or another program's file), never a row to count.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from common.config import load_config
from common.storage.runfiles import RunFiles, RunFolderError


@pytest.fixture
def files(tmp_path: Path) -> RunFiles:
    """A run folder with its config and five metrics rows, as the master writes them."""
    files = RunFiles(tmp_path / "run")
    files.create(load_config("quickstart", {"run.run_id": "run"}))
    for g in range(5):
        files.append_metrics({"generation": g, "eval_return": g + 0.5, "wall_s": 1.0})
    return files


def damage(files: RunFiles, line: int, text: str, replace: bool = False) -> bytes:
    """Put text at line (1 is the header) of metrics.csv, or in place of it; the new bytes."""
    lines = files.metrics_path.read_text().splitlines(keepends=True)
    lines[line - 1 : line - 1 + replace] = [text + "\r\n"]
    files.metrics_path.write_text("".join(lines))
    return files.metrics_path.read_bytes()


WIDTH = 22
"""Cells of a row the master writes (METRIC_FIELDS)."""


def row(generation: str, eval_return: str = "1.0") -> str:
    """A metrics row of WIDTH cells with this generation and eval_return."""
    return ",".join([generation, "", "", "", "", "", "", eval_return] + [""] * (WIDTH - 8))


DAMAGE = [
    # (line, text put there, in place of the line there?, what the error says)
    ("garbage", 4, "oops,not,a,row", False, "line 4: generation 'oops' is not a non-negative"),
    ("negative", 4, row("-1"), False, "line 4: generation '-1' is not a non-negative integer"),
    ("fraction", 4, row("2.5"), False, "line 4: generation '2.5' is not a non-negative"),
    ("repeated", 7, row("4"), False, "line 7: generation 4 again (line 6 holds it)"),
    ("repeated-earlier", 7, row("1"), False, "line 7: generation 1 again (line 3 holds it)"),
    ("missing-one", 4, "", True, "line 5: generation 3 follows generation 1: the rows of"
     " generation 2 are missing"),
    ("missing-some", 7, row("9"), False, "line 7: generation 9 follows generation 4: the rows"
     " of generation 5–8 are missing"),
    ("repeated-first", 4, row("0"), False, "line 4: generation 0 again (line 2 holds it)"),
    ("bad-cell", 4, row("2", "abc"), True, "line 4, column eval_return: 'abc' is not a number"),
    ("too-wide", 4, row("2") + ",7", True, f"line 4: {WIDTH + 1} cells where the header names"),
    ("too-short", 4, "2,1.0", True, f"line 4: 2 cells where the header names {WIDTH} columns"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("line", "text", "replace", "said"), [pytest.param(*case[1:], id=case[0]) for case in DAMAGE]
)
def test_a_damaged_metrics_row_is_named_by_its_line(
    files: RunFiles, line: int, text: str, replace: bool, said: str
) -> None:
    before = damage(files, line, text, replace)
    with pytest.raises(RunFolderError, match=re.escape(f"{files.metrics_path} {said}")):
        files.read_metrics()
    with pytest.raises(RunFolderError, match=re.escape(said)):
        files.truncate_metrics(3)  # a resume: refused, the file left as it is
    assert files.metrics_path.read_bytes() == before


def test_a_torn_last_line_is_still_left_out_with_a_warning(
    files: RunFiles, caplog: pytest.LogCaptureFixture
) -> None:
    with open(files.metrics_path, "a", newline="") as f:
        f.write("oops,not")
    assert [r["generation"] for r in files.read_metrics()] == ["0", "1", "2", "3", "4"]
    assert "its last line is cut short" in caplog.text


def test_rows_may_start_after_generation_0_and_cells_may_be_empty_or_nan(tmp_path) -> None:
    """A resume whose metrics.csv was lost writes its rows from the checkpoint's generation
    on; the fault counters of a local run are empty cells."""
    files = RunFiles(tmp_path)
    for g in (7, 8):
        files.append_metrics({"generation": g, "eval_return": float("nan"), "wall_s": ""})
    assert [r["generation"] for r in files.read_metrics()] == ["7", "8"]
    files.append_metrics({"generation": 3})
    with pytest.raises(RunFolderError, match="line 4: generation 3 after generation 8: nsres"):
        files.read_metrics()


def test_a_metrics_csv_that_is_a_folder_or_binary_is_named(files: RunFiles) -> None:
    files.metrics_path.unlink()
    files.metrics_path.mkdir()
    with pytest.raises(RunFolderError, match=f"{files.metrics_path}: cannot read it: Is a dir"):
        files.read_metrics()
    files.metrics_path.rmdir()
    files.metrics_path.write_bytes(b"generation\n\xff\xfe\n")
    with pytest.raises(RunFolderError, match=f"{files.metrics_path} is not text"):
        files.read_metrics()


def test_an_empty_config_toml_is_not_read_as_the_default_config(files: RunFiles) -> None:
    files.config_path.write_text("")
    with pytest.raises(RunFolderError, match=f"^{files.config_path} is empty: not a config"):
        files.load_config()
    files.config_path.write_text('[provenance]\nnsres_version = "0.3.0"\n')  # nothing else
    with pytest.raises(RunFolderError, match="is empty"):
        files.load_config()


def test_a_config_toml_that_is_a_folder_is_named(files: RunFiles) -> None:
    files.config_path.unlink()
    files.config_path.mkdir()
    with pytest.raises(RunFolderError, match=f"^{files.config_path}: cannot read it: Is a dir"):
        files.load_config()
