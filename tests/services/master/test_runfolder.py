"""The archive chain's head in the master's checkpoints: written every generation, resumed
as written, and, for a checkpoint an older nsres wrote without it, recomputed from the run
folder's archive (a one-line error when that archive lacks BCs the checkpoint counts). A
resume of a folder whose metrics.csv was damaged is one error naming the line, from the
master and from ``nsres run`` (before it starts any service), and the file is left alone."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from common.algorithm.strategy import State
from common.config import Config, ConfigError, load_config
from common.local import run_local
from common.protocols.chain import Chain, Head
from common.storage.archive import Archive
from common.storage.checkpoint import load_checkpoint, save_checkpoint
from common.storage.runfiles import RunFiles
from services.master.runfolder import CHAIN_KEY, resumed_state, save_checkpoints
from tests.conftest import CARTPOLE

RUN = "chain-resume"


def run_folder(root: Path) -> tuple[Config, RunFiles, State, Chain]:
    """A run folder after one generation (no checkpoint yet), and its archive's chain."""
    config = load_config(None, {**CARTPOLE, "run.run_id": RUN, "run.out_dir": str(root),
                                "run.generations": 1})  # fmt: skip
    files = RunFiles(root / RUN)
    files.create(config)
    rows: list[dict] = []
    archive = Archive(files.archive_dir)
    state = run_local(config, lambda _, m: rows.append(m), archive)
    chain = Chain(RUN, list(archive.bcs))
    archive.close()
    for row in rows:
        files.append_metrics(row)
    save_checkpoints(files, state, rows[-1], 1, config, chain.head)
    return config, files, state, chain


def drop_chain(files: RunFiles, stated: object = None) -> None:
    """Rewrite the latest checkpoint as an older nsres wrote it (no chain), or with
    ``stated`` as its chain entry."""
    state, extra = load_checkpoint(files.latest)
    extra.pop(CHAIN_KEY)
    save_checkpoint(files.latest, state, extra | ({} if stated is None else {CHAIN_KEY: stated}))


def test_a_resume_states_the_chain_the_checkpoint_holds(tmp_path) -> None:
    config, files, state, chain = run_folder(tmp_path)
    resumed = resumed_state(config, files, resume=True)
    assert resumed is not None and resumed.chain == chain.head
    assert resumed.chain.size == state.archive_size > 0


def test_an_older_checkpoint_takes_the_chain_of_its_folder(tmp_path) -> None:
    config, files, _, chain = run_folder(tmp_path)
    drop_chain(files)
    resumed = resumed_state(config, files, resume=True)
    assert resumed is not None and resumed.chain == chain.head


def test_an_older_checkpoint_without_its_archive_is_one_line(tmp_path) -> None:
    config, files, state, _ = run_folder(tmp_path)
    drop_chain(files)
    (files.archive_dir / "archive.bin").unlink()
    with pytest.raises(ConfigError, match=f"holds 0 of its {state.archive_size} BCs") as err:
        resumed_state(config, files, resume=True)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("stated", [{"size": 1}, {"size": "x", "head": "00"}, "garbage"])
def test_a_damaged_chain_entry_is_refused(tmp_path, stated) -> None:
    config, files, _, _ = run_folder(tmp_path)
    drop_chain(files, stated)
    with pytest.raises(ConfigError, match="damaged archive chain"):
        resumed_state(config, files, resume=True)


def test_a_chain_of_another_length_is_refused(tmp_path) -> None:
    config, files, state, chain = run_folder(tmp_path)
    short = Head(state.archive_size - 1, chain.heads[-2])
    drop_chain(files, {"size": short.size, "head": short.value.hex()})
    with pytest.raises(ConfigError, match=f"covers {short.size} BCs"):
        resumed_state(config, files, resume=True)


def test_a_generation_that_cannot_be_saved_ends_the_run_in_one_line_with_no_torn_row(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno
    import os

    from services.master.runfolder import saving
    from services.master.settings import RunFailure

    config, files, state, chain = run_folder(tmp_path)
    before = files.metrics_path.read_bytes()
    written = os.write

    def half_then_full(fd: int, data: bytes) -> int:
        written(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", half_then_full)
    row = {**files.read_metrics()[-1], "generation": 1}
    with (
        pytest.raises(RunFailure, match="run chain-resume: generation 1 could not be saved in"),
        saving(files, config, 1),
    ):
        files.append_metrics(row)
        save_checkpoints(files, state, row, 1, config, chain.head)
    monkeypatch.undo()
    assert files.metrics_path.read_bytes() == before  # the half row was cut off again
    assert load_checkpoint(files.latest)[0].generation == state.generation


def garble_metrics(files: RunFiles) -> bytes:
    """Put a row that is no row nsres writes before metrics.csv's first; the new bytes."""
    header, rest = files.metrics_path.read_text().split("\n", 1)
    files.metrics_path.write_text(f"{header}\ngarbage,not,a,row\n{rest}")
    return files.metrics_path.read_bytes()


def test_a_resume_of_a_damaged_metrics_csv_names_its_line(tmp_path) -> None:
    config, files, _, _ = run_folder(tmp_path)
    before = garble_metrics(files)
    said = f"{files.metrics_path} line 2: generation 'garbage' is not a non-negative integer"
    with pytest.raises(ConfigError, match=re.escape(said)) as err:
        resumed_state(config, files, resume=True)  # the master's; it crashed in int()
    assert "\n" not in str(err.value)
    assert files.metrics_path.read_bytes() == before


def test_nsres_run_resume_names_a_damaged_metrics_csv_before_starting_services(
    tmp_path, monkeypatch
) -> None:
    from services import launcher

    config, files, _, _ = run_folder(tmp_path)
    before = garble_metrics(files)
    monkeypatch.setattr(launcher, "_bus_of", None)  # a service started would fail otherwise
    with pytest.raises(ConfigError, match=re.escape(f"{files.metrics_path} line 2: generation")):
        launcher.launch(config, 1, resume=True)
    assert files.metrics_path.read_bytes() == before
