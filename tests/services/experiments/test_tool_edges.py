"""The experiment tools at their edges: the same exit code for the same mistake in every
command, a quiet end on a closed pipe, a warning when a group's runs stopped unevenly, and
replay and eval refusing in one line what they cannot write or play. Damaged run folders (a
garbage or repeated row, a folder where a file belongs, a missing score column, an empty
config.toml) and options no figure or table can honour (a NaN threshold, a dpi of 0) are
one line and exit code 2, never a traceback or a wrong number, and a run named twice counts
once."""

from __future__ import annotations

import csv
import re
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import nsres
from common.config import load_config
from common.episodes.envs import GymEnv
from common.playback import CheckpointPlayer
from common.storage.checkpoint import CheckpointError
from common.storage.runfiles import RunFiles
from services import cli

EXIT_BAD_INPUT = 2


def fake_run(root: Path, name: str, seed: int, rows: int, k: int = 10) -> None:
    """A run folder with a config and rows metrics rows of made-up scores."""
    files = RunFiles(root / name)
    files.create(load_config("quickstart", {"run.run_id": name, "run.seed": seed,
                                            "novelty.k": k}))  # fmt: skip
    with open(files.metrics_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["generation", "eval_return", "knn_mean", "lid_mean"])
        writer.writerows([g, 10.0 * g, 1.0, 1.0] for g in range(rows))


@pytest.mark.parametrize("command", ["plot", "report", "replay", "eval"])
def test_a_missing_run_folder_is_exit_code_2_for_every_tool(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [command, str(tmp_path / "nothing-here")]
    try:
        code = cli.main(argv)
    except SystemExit as stop:
        code = int(stop.code or 0)
    assert code == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"nsres {command}: ") and err.count("\n") == 1


@pytest.mark.parametrize("command", ["plot", "report", "replay", "eval"])
def test_a_name_too_long_for_the_system_is_one_line_naming_it(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`nsres report aaa…a` (300 characters) was an OSError traceback from Path.exists()."""
    name = "a" * 300
    code = tool(command, tmp_path, name)
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1, err
    assert err == f"nsres {command}: {name}/config.toml: File name too long\n"


def test_an_archive_plot_may_not_read_is_one_line_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """chmod 000 archive.bin (as root, simulated): a PermissionError traceback."""
    from common.storage.archive_file import encode_record

    run = maze_folder(tmp_path, 0, encode_record(0, np.array([1.0, 2.0], np.float32)))
    archive = run / "archive" / "archive.bin"
    read_bytes = Path.read_bytes

    def denied(path: Path) -> bytes:
        if path == archive:
            raise PermissionError(13, "Permission denied", str(path))
        return read_bytes(path)

    monkeypatch.setattr(Path, "read_bytes", denied)
    code, err = refused(["plot", str(run), "--out", str(tmp_path / "p")], capsys)
    assert code == EXIT_BAD_INPUT and err == f"nsres plot: {archive}: Permission denied\n"


@pytest.mark.parametrize("command", ["replay", "eval"])
def test_a_results_copy_without_checkpoints_says_how_to_make_them(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fake_run(tmp_path / "made", "r1", 0, rows=3)
    copy = tmp_path / "results" / "r1"  # what docs/results keeps of a run
    copy.mkdir(parents=True)
    for name in ("config.toml", "metrics.csv"):
        shutil.copy(tmp_path / "made" / "r1" / name, copy / name)
    try:
        code = cli.main([command, str(copy)])
    except SystemExit as stop:
        code = int(stop.code or 0)
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1
    assert f"{copy} has no checkpoints/ folder" in err
    assert f"`nsres run --config {copy / 'config.toml'} --out-dir runs`" in err
    with pytest.raises(ValueError, match="has no checkpoints/ folder"):
        nsres.Player(copy)
    shutil.rmtree(tmp_path / "made" / "r1" / "checkpoints")  # only the best.pt is missing:
    (tmp_path / "made" / "r1" / "checkpoints").mkdir()  # the plain message, as before
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        nsres.Player(tmp_path / "made" / "r1")


def test_a_group_cut_short_by_one_run_is_named(tmp_path: Path, capsys) -> None:
    for seed in range(3):
        fake_run(tmp_path, f"full-{seed}", seed, rows=10)
    fake_run(tmp_path, "stray", 7, rows=2)
    assert cli.main(["report", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "stray (2) of 10 stopped early" in err
    assert "cut to the 2 generations" in err


@pytest.mark.process
def test_a_closed_pipe_ends_the_report_quietly(tmp_path: Path) -> None:
    for k in range(1, 400):  # 399 groups: far more than a pipe holds before head reads
        fake_run(tmp_path, f"r{k}", 0, rows=3, k=k)
    cmd = f"{sys.executable} -m services.cli report {tmp_path} --format csv | head -1"
    done = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.stdout.startswith("group,") and "Traceback" not in done.stderr, done.stderr
    assert "BrokenPipe" not in done.stderr


def tool(command: str, root: Path, *argv: str) -> int:
    """Run report or plot (figures to root/plots) in this process; its exit code."""
    out = ["--out", str(root / "plots")] if command == "plot" else []
    try:
        return cli.main([command, *argv, *out])
    except SystemExit as stop:  # a bad option, refused by argparse
        return int(stop.code or 0)


def one_error(command: str, runs: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """The one error line of report or plot of runs, which must end with exit code 2."""
    capsys.readouterr()
    assert tool(command, runs, str(runs)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"nsres {command}: ") and err.count("\n") == 1, err
    return err


def three_runs(root: Path) -> Path:
    """Three repeats of one experiment, 10 rows each, under root/runs; their folder."""
    for seed in range(3):
        fake_run(root / "runs", f"s{seed}", seed, rows=10)
    return root / "runs"


@pytest.mark.parametrize("command", ["plot", "report"])
def test_a_garbage_or_repeated_metrics_row_is_one_line_naming_its_line(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = three_runs(tmp_path)
    metrics = runs / "s1" / "metrics.csv"
    rows = metrics.read_text().splitlines(keepends=True)
    metrics.write_text("".join([*rows[:4], "oops,not,a,row\r\n", *rows[4:]]))
    err = one_error(command, runs, capsys)
    assert f"{metrics} line 5: generation 'oops' is not a non-negative integer" in err
    metrics.write_text("".join([*rows, rows[4]]))  # generation 3 again, after 9
    err = one_error(command, runs, capsys)
    assert f"{metrics} line 12: generation 3 again (line 5 holds it)" in err


@pytest.mark.parametrize("command", ["plot", "report"])
@pytest.mark.parametrize("name", ["metrics.csv", "config.toml"])
def test_a_folder_where_a_run_file_belongs_is_one_line(
    command: str, name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = three_runs(tmp_path)
    (runs / "s2" / name).unlink()
    (runs / "s2" / name).mkdir()
    err = one_error(command, runs, capsys)
    assert f"{runs / 's2' / name}: cannot read it: Is a directory" in err


def test_an_empty_config_toml_is_one_line_not_the_default_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = three_runs(tmp_path)
    (runs / "s0" / "config.toml").write_text("")
    err = one_error("report", runs, capsys)
    assert f"{runs / 's0' / 'config.toml'} is empty: not a config nsres wrote" in err


@pytest.mark.parametrize("command", ["plot", "report"])
def test_a_run_without_the_score_column_is_one_line_naming_it(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = three_runs(tmp_path)
    metrics = runs / "s0" / "metrics.csv"
    with open(metrics, "w", newline="") as f:
        csv.writer(f).writerows([["generation", "knn_mean", "lid_mean"], [0, 1.0, 1.0]])
    err = one_error(command, runs, capsys)
    assert f"{metrics} has no eval_return column" in err
    assert tool(command, runs, str(runs / "s1"), str(runs / "s2")) == 0  # the others read


def test_a_run_named_twice_is_counted_once(tmp_path: Path, capsys) -> None:
    runs = three_runs(tmp_path)
    assert cli.main(["report", str(runs), str(runs / "s1"), "--format", "csv"]) == 0
    out, err = capsys.readouterr()
    (row,) = csv.DictReader(out.splitlines())
    assert row["runs"] == "3"
    assert f"run folder {runs / 's1'} is named twice" in err


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "ten"])
@pytest.mark.parametrize("flag", ["--threshold", "--score"])
def test_a_threshold_that_is_not_a_finite_number_is_refused(
    flag: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = three_runs(tmp_path)
    assert tool("report", runs, str(runs), f"{flag}={value}") == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"argument {flag}: must be a" in err and f"number, got '{value}'" in err


@pytest.mark.parametrize(
    ("value", "shown"),
    [("12345", "12345"), ("209.99", "209.99"), ("-1e3", "-1000"), ("-5", "-5"), ("-.5", "-0.5"),
     ("-2.5E-1", "-0.25"), ("0.1234567", "0.1234567")],
)  # fmt: skip
def test_a_threshold_is_shown_as_given_and_may_be_negative(
    value: str, shown: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--threshold 209.99 read 210 and 12345 1.234e+04 (4 digits), and -1e3 was taken for
    an option (maze returns can be negative)."""
    runs = three_runs(tmp_path)
    assert tool("report", runs, str(runs), "--threshold", value) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert f"| runs reaching {shown} |" in out and f"Threshold {shown} (given)." in out
    assert tool("report", runs, str(runs), "--format", "csv", "--threshold", value) == 0
    (row,) = csv.DictReader(capsys.readouterr().out.splitlines())
    assert float(row["threshold"]) == float(value)


@pytest.mark.parametrize("value", ["0", "-5", "9", "1201", "100000", "1e3", "high"])
def test_a_dpi_out_of_bounds_is_refused_before_drawing(
    value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = three_runs(tmp_path)
    assert tool("plot", runs, str(runs), f"--dpi={value}") == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"argument --dpi: must be a whole number from 10 to 1200, got '{value}'" in err
    assert not (runs / "plots").exists()


@pytest.fixture(scope="module")
def played(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two tiny run folders written by nsres.run_local: a Frostbite run (1 M parameters) and
    a maze run (16), whose latest checkpoints record the config they started with."""
    root = tmp_path_factory.mktemp("played")
    tiny = {"strategy.population": 4, "run.generations": 1}
    frostbite = load_config(
        "quickstart",
        tiny
        | {"env.timestep_limit": 40, "policy.ref_batch_size": 16, "run.run_id": "fb"}
        | {"strategy.noise_table_size": 2_000_000},
    )
    maze = load_config("maze-es", tiny | {"strategy.noise_table_size": 100_000, "run.run_id": "mz"})
    for config in (frostbite, maze):
        nsres.run_local(config, out_dir=root)
    return {"frostbite": root / "fb", "maze": root / "mz"}


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """(exit code, stderr) of an nsres command that stops with SystemExit or returns."""
    capsys.readouterr()
    try:
        code = cli.main(argv)
    except SystemExit as stop:
        code = int(stop.code or 0)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return code, err


def never_played(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if an episode is played."""

    def play(*_: object, **__: object) -> None:
        raise AssertionError("the episode was played before the output was known writable")

    monkeypatch.setattr(CheckpointPlayer, "play", play)


@pytest.mark.parametrize("out", ["/proc/nsres-no-such.mp4", "/proc/nsres-no-such/v.gif"])
def test_replay_to_an_unwritable_file_says_so_before_playing(
    out: str, played, capsys, monkeypatch
) -> None:
    """It was a RuntimeError traceback for MP4, and for GIF one after the whole episode."""
    never_played(monkeypatch)
    code, err = refused(["replay", str(played["frostbite"]), "--out", out], capsys)
    assert code == 1 and err.startswith(f"nsres replay: cannot write {out}: ")


def test_replay_into_a_run_folder_it_cannot_write_says_so_before_playing(
    played, capsys, monkeypatch, tmp_path
) -> None:
    """(As root, chmod cannot make a folder unwritable: a file where replays/ goes can.)"""
    run = tmp_path / "fb"
    shutil.copytree(played["frostbite"], run)
    (run / "replays").write_text("in the way")
    never_played(monkeypatch)
    code, err = refused(["replay", str(run)], capsys)
    assert code == 1 and err.startswith(f"nsres replay: cannot write {run / 'replays'}/best-p")
    assert err.rstrip().endswith("give --out FILE.mp4 in a folder you can write")


def test_the_check_that_out_is_writable_leaves_no_trace(tmp_path) -> None:
    """An existing file keeps what it held (until the video is written), a new one goes."""
    video = tmp_path / "v.gif"
    video.write_bytes(b"old")
    checked = tmp_path / "new.gif"
    from services.experiments.replay import check_writable

    check_writable(video)
    check_writable(checked)
    assert video.read_bytes() == b"old" and not checked.exists()


def test_eval_of_another_runs_checkpoint_names_it_and_the_config(played, capsys, tmp_path) -> None:
    """It was `ValueError: θ has length 16, the policy needs 1009058` with a traceback."""
    theirs = played["maze"] / "checkpoints" / "best.pt"
    code, err = refused(["eval", str(played["frostbite"]), "--checkpoint", str(theirs)], capsys)
    assert code == 2
    config = played["frostbite"] / "config.toml"  # the latest.pt beside it says whose it is
    assert err.startswith(f"nsres eval: {theirs} is another run's: {config} is not the config")
    assert "(env.id: 'Frostbite' in config.toml, 'nsres/HardMaze-v0' at start, as " in err
    alone = tmp_path / "best.pt"  # no latest.pt beside it: the θ's size still tells
    shutil.copyfile(theirs, alone)
    code, err = refused(["eval", str(played["frostbite"]), "--checkpoint", str(alone)], capsys)
    assert code == 2
    assert err.startswith(f"nsres eval: {alone}: its θ has 16 parameters, the policy of")
    assert f"{config} (env Frostbite) needs" in err


def test_eval_refuses_another_maze_runs_best_pt(played, capsys, tmp_path) -> None:
    """Another run's best.pt of the same θ size was checked against this run's latest.pt,
    which matches this config.toml, so it played and was reported as this run's best.pt."""
    tiny = {"strategy.population": 4, "run.generations": 1, "strategy.noise_table_size": 100_000}
    nsres.run_local(load_config("maze-es", tiny | {"run.run_id": "mz2"}), out_dir=tmp_path)
    theirs = played["maze"] / "checkpoints" / "best.pt"
    code, err = refused(["eval", str(tmp_path / "mz2"), "--checkpoint", str(theirs)], capsys)
    assert code == 2, err
    config = tmp_path / "mz2" / "config.toml"
    assert err.startswith(f"nsres eval: {theirs} is another run's: {config} is not the config")
    assert f"(run.run_id: 'mz2' in config.toml, 'mz' at start, as {theirs.parent}" in err
    own = tmp_path / "mz2" / "checkpoints" / "best.pt"  # its own best.pt still plays
    assert (
        cli.main(["eval", str(tmp_path / "mz2"), "--checkpoint", str(own), "--episodes", "1"]) == 0
    )


def test_eval_refuses_a_config_toml_edited_since_the_run_started(played, capsys, tmp_path) -> None:
    """Frostbite's weights played Alien without a word; more generations are no change."""
    run = tmp_path / "fb"
    shutil.copytree(played["frostbite"], run)
    config = run / "config.toml"
    config.write_text(config.read_text().replace('id = "Frostbite"', 'id = "Alien"'))
    code, err = refused(["eval", str(run), "--episodes", "1"], capsys)
    assert code == 2 and err.startswith(f"nsres eval: {config} is not the config ")
    assert "(env.id: 'Alien' in config.toml, 'Frostbite' at start, as " in err
    text = config.read_text().replace('id = "Alien"', 'id = "Frostbite"')
    config.write_text(text.replace("generations = 1", "generations = 5"))
    assert cli.main(["eval", str(run), "--episodes", "1"]) == 0


def test_replay_of_a_maze_run_records_its_drawing_of_the_eval_episode(
    played, capsys, tmp_path, monkeypatch
) -> None:
    """It was `records ALE screens; nsres/HardMaze-v0 is not an Atari game`."""
    gif = tmp_path / "maze.gif"
    argv = ["replay", str(played["maze"]), "--seed", "3", "--out", str(gif), "--scale", "1"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    episode = nsres.Player(played["maze"]).play(seed=3)
    assert f"return {episode.episode_return:g} in {episode.length} steps" in out
    assert f"({episode.length + 1} frames, 10 fps)" in out
    with Image.open(gif) as image:
        assert image.n_frames == episode.length + 1 and image.size == (160, 160 + 24)
        assert image.info["duration"] == 100
    seen: list[float] = []
    closed: list[str] = []
    monkeypatch.setattr(GymEnv, "close", lambda env: closed.append(env.env_id))
    watched = nsres.Player(played["maze"]).play(3, lambda rgb, so_far: seen.append(so_far))
    assert closed == ["nsres/HardMaze-v0"]  # the env made to draw, not the player's own
    assert (watched.episode_return, watched.length) == (episode.episode_return, episode.length)
    np.testing.assert_array_equal(watched.bc, episode.bc)  # the same episode, watched
    assert len(seen) == episode.length + 1
    assert seen[-1] == pytest.approx(episode.episode_return)


class Blind(gym.Env):
    """A one-step env that declares no render mode."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), float(action), True, False, {}


class NeedsPygame(Blind):
    """Declares rgb_array, as CartPole does, but its drawing library is not installed."""

    metadata = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def render(self):
        raise gym.error.DependencyNotInstalled("pygame is not installed, run `pip install ...`")


class GreyFrame(NeedsPygame):
    """Draws a frame without colour channels."""

    def render(self):
        return np.zeros((4, 4), np.uint8)


@pytest.mark.parametrize(
    ("env", "says"),
    [
        (Blind, "its metadata lists render modes [], not 'rgb_array'"),
        (NeedsPygame, "pygame is not installed, run `pip install ...`"),
        (GreyFrame, "render() gave ndarray(4, 4), not an RGB frame (height, width, 3)"),
    ],
)
def test_replay_of_an_env_that_cannot_draw_is_one_line_and_leaves_no_file(
    env: type, says: str, capsys, tmp_path
) -> None:
    env_id = f"tests/{env.__name__}-v0"
    nsres.register_env(env_id, env, disable_env_checker=True)
    tiny = {"env.id": env_id, "policy.hidden": [], "strategy.population": 4}
    tiny |= {"strategy.noise_table_size": 10_000, "run.generations": 1, "run.run_id": "b"}
    nsres.run_local(load_config(None, tiny), out_dir=tmp_path)
    video = tmp_path / "never.mp4"
    code, err = refused(["replay", str(tmp_path / "b"), "--out", str(video)], capsys)
    assert code == 2 and not video.exists()
    assert err.startswith(f"nsres replay: env {env_id!r} cannot draw its frames: {says}")
    assert err.rstrip().endswith("nsres eval plays it without frames")
    assert refused(["replay", str(tmp_path / "b")], capsys)[0] == 2
    assert not (tmp_path / "b" / "replays").exists()  # the default file's folder is not left
    assert cli.main(["eval", str(tmp_path / "b"), "--episodes", "1"]) == 0


def test_plot_of_maze_runs_draws_where_their_archives_ended(played, capsys, tmp_path) -> None:
    """The maze's figure came only from a results script; nsres plot draws it for any maze
    runs, from their archives read only, and leaves out what has no archive."""
    from common.analysis.maze import archive_points
    from common.analysis.runs import load_groups
    from services.experiments.plot import maze_arms

    groups = load_groups([played["maze"], played["frostbite"]])
    arms = maze_arms(groups)
    assert list(arms) == ["ES (1 run)"]  # the Frostbite group has none
    np.testing.assert_array_equal(arms["ES (1 run)"][0], archive_points(played["maze"]))
    archive = played["maze"] / "archive" / "archive.bin"
    before = archive.read_bytes()
    assert cli.main(["plot", str(played["maze"]), "--out", str(tmp_path / "p")]) == 0
    assert str(tmp_path / "p" / "maze.png") in capsys.readouterr().out
    assert (tmp_path / "p" / "maze.svg").is_file() and archive.read_bytes() == before
    copy = tmp_path / "copy" / "mz"  # a results copy: config and metrics only
    copy.mkdir(parents=True)
    for name in ("config.toml", "metrics.csv"):
        shutil.copy(played["maze"] / name, copy / name)
    assert maze_arms(load_groups([copy])) == {}
    assert cli.main(["plot", str(copy), "--out", str(tmp_path / "q")]) == 0
    assert not (tmp_path / "q" / "maze.png").exists()


def test_plot_of_a_maze_run_with_a_damaged_archive_is_one_line(played, capsys, tmp_path) -> None:
    run = tmp_path / "mz"
    shutil.copytree(played["maze"], run)
    archive = run / "archive" / "archive.bin"
    blob = bytearray(archive.read_bytes())
    blob[30] ^= 0xFF  # inside the first record
    archive.write_bytes(bytes(blob))
    code, err = refused(["plot", str(run), "--out", str(tmp_path / "p")], capsys)
    assert code == 2 and err.startswith(f"nsres plot: archive {archive} is damaged at byte")
    assert archive.read_bytes() == bytes(blob)


def maze_folder(root: Path, seed: int, archive: bytes | None) -> Path:
    """A hand-made maze run (``maze-es``, 3 rows) with this archive.bin (None: none)."""
    files = RunFiles(root / f"mz-s{seed}")
    files.create(load_config("maze-es", {"run.run_id": f"mz-s{seed}", "run.seed": seed}))
    with open(files.metrics_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["generation", "eval_return", "knn_mean", "lid_mean"])
        writer.writerows([g, -2.0 + g, 1.0, 1.0] for g in range(3))
    if archive is not None:
        (files.archive_dir / "archive.bin").write_bytes(archive)
    return files.root


def test_plot_of_a_maze_archive_of_other_bytes_is_one_line_not_an_empty_panel(
    capsys, tmp_path
) -> None:
    garbage = np.random.default_rng(1).bytes(500)
    run = maze_folder(tmp_path / "runs", 0, garbage)
    code, err = refused(["plot", str(run), "--out", str(tmp_path / "p")], capsys)
    archive = run / "archive" / "archive.bin"
    assert code == 2 and err == (
        f"nsres plot: {archive}: not one archive record in its 500 bytes, so it is not an"
        " nsres archive file; the file is left unchanged\n"
    )
    assert archive.read_bytes() == garbage and not (tmp_path / "p").exists()


def test_a_maze_panel_counts_the_runs_it_draws(tmp_path) -> None:
    """A panel said "ES (2 runs)" over one run's archive: it counted a run it did not draw."""
    from common.analysis.runs import load_groups
    from common.storage.archive_file import encode_record
    from services.experiments.plot import maze_arms

    record = encode_record(0, np.array([1.0, 2.0], np.float32))
    maze_folder(tmp_path, 0, record)
    maze_folder(tmp_path, 1, None)  # a results copy: no archive
    arms = maze_arms(load_groups([tmp_path]))
    assert list(arms) == ["ES (1 run; 1 without an archive)"]
    np.testing.assert_array_equal(arms["ES (1 run; 1 without an archive)"], [[[1.0, 2.0]]])
    maze_folder(tmp_path, 1, record)
    assert list(maze_arms(load_groups([tmp_path]))) == ["ES (2 runs)"]


class Drawn(Blind):
    """Draws a 4 × 6 frame whose red channel counts its steps, as the API page says."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012

    def __init__(self, render_mode=None):
        self.render_mode, self.steps = render_mode, 0

    def reset(self, *, seed=None, options=None):
        self.steps = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.steps += 1
        return super().step(action)

    def render(self):
        return np.full((4, 6, 3), self.steps, np.uint8)


def drawn_run(root: Path) -> Path:
    """A one-generation run ``d`` of tests/Drawn-v0 (registered once) under root."""
    if "tests/Drawn-v0" not in gym.registry:
        nsres.register_env("tests/Drawn-v0", Drawn, disable_env_checker=True)
    tiny = {"env.id": "tests/Drawn-v0", "policy.hidden": [], "strategy.population": 4}
    tiny |= {"strategy.noise_table_size": 10_000, "run.generations": 1, "run.run_id": "d"}
    nsres.run_local(nsres.load_config(None, tiny), out_dir=root)
    return root / "d"


def test_a_registered_env_that_draws_itself_is_recorded(capsys, tmp_path) -> None:
    drawn_run(tmp_path)
    frames: list[np.ndarray] = []
    episode = nsres.Player(tmp_path / "d").play(0, lambda rgb, _: frames.append(rgb.copy()))
    assert episode.length == 1 and [f[0, 0, 0] for f in frames] == [0, 1]
    gif = tmp_path / "d.gif"
    assert cli.main(["replay", str(tmp_path / "d"), "--out", str(gif), "--scale", "2"]) == 0
    assert "(2 frames, 4 fps)" in capsys.readouterr().out
    with Image.open(gif) as image:
        assert image.n_frames == 2 and image.size == (12, 8 + 24)


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_ctrl_c_during_a_replay_leaves_no_cut_video_and_the_old_file_whole(
    suffix: str, capsys, tmp_path, monkeypatch
) -> None:
    """Ctrl-C after the first frame left a cut video that looked complete, written over
    the --out file that was there."""
    from services.experiments import replay

    run = str(drawn_run(tmp_path))
    out = tmp_path / "out"
    out.mkdir()
    video = out / f"v{suffix}"
    video.write_bytes(b"an older video")
    annotate, frames = replay.annotate, []

    def interrupted(rgb: np.ndarray, scale: int, text: str) -> np.ndarray:
        if frames:
            raise KeyboardInterrupt  # after the first frame of two
        frames.append(rgb)
        return annotate(rgb, scale, text)

    monkeypatch.setattr(replay, "annotate", interrupted)
    assert cli.main(["replay", run, "--out", str(video)]) == 130
    assert video.read_bytes() == b"an older video" and list(out.iterdir()) == [video]
    new = out / f"new{suffix}"
    frames.clear()
    assert cli.main(["replay", run, "--out", str(new)]) == 130
    assert list(out.iterdir()) == [video]
    monkeypatch.setattr(replay, "annotate", annotate)
    capsys.readouterr()
    assert cli.main(["replay", run, "--out", str(video)]) == 0
    assert f"wrote {video} (2 frames" in capsys.readouterr().out
    assert video.stat().st_size > 100 and list(out.iterdir()) == [video]
    assert cli.main(["replay", run]) == 0  # the default name, which carries the return
    (made,) = (tmp_path / "d" / "replays").iterdir()
    assert re.fullmatch(r"best-p\d-seed0-return-?[\d.]+\.mp4", made.name), made.name


class BreaksWhenDrawn(Drawn):
    """Plays well in training; made to draw, its step breaks gymnasium's API."""

    def step(self, action):
        obs, reward, *rest = super().step(action)
        return (obs, float("nan") if self.render_mode else reward, *rest)


def test_an_env_that_breaks_during_a_replay_is_one_line_without_the_eval_hint(
    capsys, tmp_path
) -> None:
    nsres.register_env("tests/BreaksWhenDrawn-v0", BreaksWhenDrawn, disable_env_checker=True)
    tiny = {"env.id": "tests/BreaksWhenDrawn-v0", "policy.hidden": [], "strategy.population": 4}
    tiny |= {"strategy.noise_table_size": 10_000, "run.generations": 1, "run.run_id": "b"}
    nsres.run_local(nsres.load_config(None, tiny), out_dir=tmp_path)
    video = tmp_path / "v.gif"
    code, err = refused(["replay", str(tmp_path / "b"), "--out", str(video)], capsys)
    assert code == 2 and not video.exists()
    assert err == "nsres replay: env 'tests/BreaksWhenDrawn-v0': a reward of nan\n"
