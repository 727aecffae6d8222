"""What --resume may do, and a run folder that holds another run: every refusal is one line
with exit code 2, before any service starts (the run folders are made here, by hand, in
this process); one real resume that takes more generations."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import pytest

from common.config import Config, ConfigError, load_config
from common.local import run_local
from common.storage.archive import Archive
from common.storage.runfiles import RunFiles
from services import cli
from services.master.runfolder import save_checkpoints
from tests.conftest import CARTPOLE

RUN = "resume-me"


def nsres(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """An nsres command in this process: (exit code, stderr)."""
    capsys.readouterr()
    code = cli.main(list(argv))
    return code, capsys.readouterr().err


def checkpointed(root: Path, **overrides: object) -> tuple[Config, RunFiles]:
    """A run folder as a run leaves it after one generation: config, metrics, checkpoint."""
    config = load_config(None, {**CARTPOLE, "run.run_id": RUN, "run.out_dir": str(root),
                                "run.generations": 1, **overrides})  # fmt: skip
    files = RunFiles(root / RUN)
    files.create(config)
    rows: list[dict] = []
    archive = Archive(files.archive_dir)
    state = run_local(config, lambda _, m: rows.append(m), archive)
    archive.close()
    for row in rows:
        files.append_metrics(row)
    save_checkpoints(files, state, rows[-1], 1, config)
    return config, files


def test_resume_needs_a_run_and_a_checkpoint(capsys, tmp_path) -> None:
    out = ["--out-dir", str(tmp_path)]
    code, err = nsres(capsys, "run", "--resume", *out)
    assert code == 2 and "--resume needs --run-id" in err
    code, err = nsres(capsys, "run", "--resume", "--run-id", "typo", *out)
    assert code == 2 and f"no run at {tmp_path / 'typo'} (no config.toml)" in err
    RunFiles(tmp_path / "early").create(load_config(None, {**CARTPOLE, "run.run_id": "early"}))
    code, err = nsres(capsys, "run", "--resume", "--run-id", "early", *out)
    assert code == 2 and "no checkpoint at" in err and "starts afresh without --resume" in err
    assert not (tmp_path / "quickstart").exists() and len(list(tmp_path.iterdir())) == 1


def test_resume_refuses_every_change_but_more_generations(capsys, tmp_path) -> None:
    checkpointed(tmp_path)
    base = ["run", "--resume", "--run-id", RUN, "--out-dir", str(tmp_path)]
    for extra, field in [
        (["--seed", "5"], "run.seed: 0 in"),
        (["--set", "strategy.sigma=0.5"], "strategy.sigma: 0.02 in"),
        (["--preset", "frostbite-lid"], "a resumed run keeps its config (env.id: "),
    ]:
        code, err = nsres(capsys, *base, *extra)
        assert code == 2 and field in err, (extra, err)
        assert err.count("\n") == 1  # one line, no traceback


def test_resume_refuses_fewer_generations_than_the_run_has_done(capsys, tmp_path) -> None:
    """It said `finished` and wrote generations = 1 into config.toml beside 2 rows."""
    _, files = checkpointed(tmp_path, **{"run.generations": 2})
    before = files.config_path.read_text()
    for fewer in (["--generations", "1"], ["--set", "run.generations=1"]):
        code, err = nsres(capsys, "run", "--resume", "--run-id", RUN, "--out-dir", str(tmp_path),
                          *fewer)  # fmt: skip
        assert code == 2 and err.count("\n") == 1
        assert "run.generations = 1 is fewer than the 2 generations run resume-me has done" in err
    assert files.config_path.read_text() == before


def test_the_same_preset_line_again_with_resume_names_the_run(tmp_path) -> None:
    from services.args import resolve_config

    config, files = checkpointed(tmp_path)
    preset = tmp_path / "my.toml"  # a preset file that names the run and its folder
    preset.write_text(files.config_path.read_text())
    args = argparse.Namespace(
        preset=str(preset),
        config=None,
        overrides=[],
        run_id=None,
        generations=9,
        seed=None,
        out_dir=None,
        resume=True,
    )
    resumed = resolve_config(args)
    assert resumed.run.run_id == RUN and resumed.run.generations == 9
    assert resumed.replace(**{"run.generations": config.run.generations}) == config
    args.overrides = ["strategy.sigma=0.5"]
    with pytest.raises(ConfigError, match="a resumed run keeps its config"):
        resolve_config(args)


def test_the_same_config_file_line_again_with_resume_names_the_run(capsys, tmp_path) -> None:
    """--config exp.toml --resume read the config.toml beside exp.toml: a traceback when there
    was none, another run's config when there was one. The file is now what --preset's is:
    the run it names is resumed, and a change made to it since is refused."""
    from services.args import resolve_config

    config, files = checkpointed(tmp_path)
    started = tmp_path / "experiment.toml"  # the file the master line gave, run id and all
    started.write_text(files.config_path.read_text())
    (tmp_path / "config.toml").write_text(files.config_path.read_text().replace("[8]", "[9]"))
    args = argparse.Namespace(config=str(started), preset=None, overrides=[], run_id=None,
                              generations=9, seed=None, out_dir=None, resume=True)  # fmt: skip
    resumed = resolve_config(args)
    assert resumed.run.run_id == RUN and resumed.run.generations == 9
    assert resumed.replace(**{"run.generations": config.run.generations}) == config
    started.write_text(files.config_path.read_text().replace("hidden = [8]", "hidden = [9]"))
    for command in ("run", "master"):
        code, err = nsres(capsys, command, "--resume", "--config", str(started))
        assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
        assert "a resumed run keeps its config (policy.hidden: [8] in" in err


def test_a_config_edited_since_the_checkpoint_is_refused_naming_the_field(capsys, tmp_path) -> None:
    _, files = checkpointed(tmp_path)
    text = files.config_path.read_text().replace("hidden = [8]", "hidden = [9]")
    files.config_path.write_text(text)
    code, err = nsres(capsys, "run", "--resume", "--run-id", RUN, "--out-dir", str(tmp_path))
    assert code == 2 and "is not the config run 'resume-me' started with" in err
    assert "policy.hidden: [9] now, [8] at start" in err


def test_a_checkpoint_holding_a_pickle_is_one_line(capsys, tmp_path) -> None:
    _, files = checkpointed(tmp_path)
    import torch

    torch.save({"evil": object()}, files.latest)  # a pickled object: weights_only refuses it
    code, err = nsres(capsys, "run", "--resume", "--run-id", RUN, "--out-dir", str(tmp_path))
    assert code == 2 and "--resume:" in err and "Traceback" not in err


def test_a_stale_archive_of_another_run_is_refused_and_left_alone(capsys, tmp_path) -> None:
    files = RunFiles(tmp_path / RUN)
    files.create(load_config(None, {**CARTPOLE, "run.run_id": RUN, "run.seed": 1}))
    archive = Archive(files.archive_dir)
    archive.add(0, np.zeros(4, np.float32))
    archive.close()
    before = (files.archive_dir / "archive.bin").read_bytes()
    files.config_path.unlink()  # no metrics, no checkpoint, no config: only the archive
    code, err = nsres(capsys, "run", "--run-id", RUN, "--out-dir", str(tmp_path))
    assert code == 2 and "holds the archive of another run" in err
    assert (files.archive_dir / "archive.bin").read_bytes() == before


@pytest.mark.process
def test_a_resumed_run_takes_more_generations(capsys, tmp_path) -> None:
    checkpointed(tmp_path)
    code, err = nsres(capsys, "run", "--resume", "--run-id", RUN, "--out-dir", str(tmp_path),
                      "--generations", "2", "--workers", "1")  # fmt: skip
    assert code == 0, err
    with open(tmp_path / RUN / "metrics.csv", newline="") as f:
        assert [row["generation"] for row in csv.DictReader(f)] == ["0", "1"]
    assert RunFiles(tmp_path / RUN).load_config().run.generations == 2


@pytest.mark.parametrize("damage", ["missing", "header only", "a row cut off"])
def test_a_resume_whose_metrics_lack_rows_the_checkpoint_has_done_is_refused(
    capsys, tmp_path, damage: str
) -> None:
    """It resumed and appended after the gap: `nsres report` then refused the folder
    (`generation 2 follows generation 0: the rows of generation 1 are missing`)."""
    _, files = checkpointed(tmp_path, **{"run.generations": 2})
    lines = files.metrics_path.read_text().splitlines(True)
    if damage == "missing":
        files.metrics_path.unlink()
    else:
        files.metrics_path.write_text("".join(lines[: 1 if damage == "header only" else 2]))
    before = folder_files(files.root)
    argv = ["run", "--resume", "--run-id", RUN, "--out-dir", str(tmp_path), "--generations", "3"]
    code, err = nsres(capsys, *argv)
    said = {
        "missing": "is missing: it held the rows of the 2 generations its checkpoint has done",
        "header only": "lacks the rows of generations 0–1 of the 2 its checkpoint has done",
        "a row cut off": "lacks the row of generation 1 of the 2 its checkpoint has done",
    }[damage]
    assert code == 2 and err.count("\n") == 1, err
    assert f"--resume: {files.metrics_path} {said}; put the run's metrics.csv back" in err
    assert folder_files(files.root) == before


def folder_files(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder but its lock, by path: to see that nothing changed."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }
