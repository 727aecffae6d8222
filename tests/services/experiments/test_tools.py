"""Experiment tools on tiny real runs: sweep, plot, report, eval, replay, TensorBoard.

Once per module: a real 2-seed KNN sweep on CartPole (``nsres sweep``, real processes on a
real router), two in-process LID runs of the same config (``common.local.run_local``,
written like the master writes), and a one-generation Frostbite run for the video. Every
number a command prints is checked against one computed here independently, from the CSV
(via the csv module) or by running the Evaluator.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import math
import re
import shutil
import statistics
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from common.algorithm.noise import NoiseTable
from common.algorithm.tasks import Task
from common.analysis import runs as analysis
from common.analysis import sweeps
from common.config import load_config
from common.episodes.rollout import Evaluator
from common.episodes.setup import reference_batch
from common.storage.checkpoint import load_checkpoint
from common.storage.runfiles import RunFiles
from services import cli
from tests.support.runs import fake_run, local_run
from tests.support.tiers import starts_processes

CARTPOLE = [
    "env.id=CartPole-v1",
    "strategy.population=10",
    "strategy.noise_table_size=100000",
    "run.generations=3",
]
TIMING = {"wall_s", "dropped_results", "reassigned_tasks"}
SEEDS = (2, 3)
"""The KNN sweep's seeds: seed 2's best checkpoint is generation 1 (one to rewind to), seed
3's its last (in-process runs of this config, at the commit that chose them)."""


def has_tensorboard() -> bool:
    """Whether the optional tensorboard package is installed."""
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def sweep_argv(out: Path, *extra: str) -> list[str]:
    """nsres sweep of CARTPOLE with KNN over SEEDS, k = 10."""
    sets = [a for s in CARTPOLE for a in ("--set", s)]
    return [
        "sweep",
        "--preset",
        "quickstart",
        *sets,
        "--set",
        "novelty.kind=knn",
        "--seeds",
        ",".join(map(str, SEEDS)),
        "--k",
        "10",
        "--workers",
        "1",
        "--name",
        "cp-knn",
        "--out-dir",
        str(out),
        *extra,
    ]


def read_csv(path: Path) -> list[dict[str, str]]:
    """Rows of a CSV file, read without nsres code."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def column(path: Path, name: str) -> list[float]:
    """One column of a run's metrics.csv as floats."""
    return [float(r[name]) for r in read_csv(path / "metrics.csv")]


def nsres(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Run an nsres command in this process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
@starts_processes
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The module's tiny real runs: KNN sweep (real processes), LID local, Frostbite local."""
    root = tmp_path_factory.mktemp("tools")
    out = root / "sweep"
    extra = ["--tensorboard"]
    stdout = io.StringIO()
    real_stdout, sys.stdout = sys.stdout, stdout
    try:
        code = cli.main(sweep_argv(out, *extra))
    finally:
        sys.stdout = real_stdout
    lid_dir = root / "local"
    base = {k: v for k, v in (s.split("=") for s in CARTPOLE)}
    lid = [
        local_run(
            load_config(
                "quickstart",
                base
                | {
                    "novelty.kind": "lid",
                    "run.seed": seed,
                    "run.run_id": f"cp-lid-k10-s{seed}",
                    "run.out_dir": str(lid_dir),
                },
            )
        )
        for seed in (0, 1)
    ]
    frostbite = local_run(
        load_config(
            "quickstart",
            {
                "env.timestep_limit": 40,
                "policy.ref_batch_size": 16,
                "strategy.population": 4,
                "strategy.noise_table_size": 2_000_000,
                "run.generations": 1,
                "run.run_id": "fb-tiny",
                "run.out_dir": str(root / "atari"),
            },
        )
    )
    return {
        "code": code,
        "stdout": stdout.getvalue(),
        "sweep": out,
        "knn": [out / f"cp-knn-k10-s{seed}" for seed in SEEDS],
        "lid": lid,
        "frostbite": frostbite,
        "root": root,
    }


# --- sweep ----------------------------------------------------------------------------


def test_sweep_runs_every_seed_and_summarises_them(runs) -> None:
    assert runs["code"] == 0
    for seed, path in zip(SEEDS, runs["knn"], strict=True):
        config = RunFiles(path).load_config()
        assert (config.run.seed, config.novelty.k, config.novelty.kind.value) == (seed, 10, "knn")
        assert [r["generation"] for r in read_csv(path / "metrics.csv")] == ["0", "1", "2"]
        assert (path / "checkpoints" / "best.pt").exists()
    summary = read_csv(runs["sweep"] / "cp-knn-sweep.csv")
    assert [r["run_id"] for r in summary] == [f"cp-knn-k10-s{seed}" for seed in SEEDS]
    assert [r["status"] for r in summary] == ["ran", "ran"]
    for row, path in zip(summary, runs["knn"], strict=True):
        assert float(row["max_eval_return"]) == max(column(path, "eval_return"))
        assert float(row["max_return"]) == max(column(path, "return_max"))
        assert int(row["generations"]) == 3


# --- plot -----------------------------------------------------------------------------


def test_plot_writes_valid_png_and_svg(runs, capsys, tmp_path) -> None:
    out = tmp_path / "plots"
    code, stdout, _ = nsres(
        capsys, "plot", str(runs["sweep"]), *map(str, runs["lid"]), "--out", str(out)
    )
    assert code == 0
    assert "CartPole-v1 NSR-ES (KNN) k=10: 2 runs" in stdout
    assert "CartPole-v1 NSR-ES (LID) k=10: 2 runs" in stdout
    for name in ("scores", "novelty"):
        with Image.open(out / f"{name}.png") as image:
            assert image.format == "PNG" and image.width > 300 and image.height > 200
            image.verify()
        assert ET.parse(out / f"{name}.svg").getroot().tag.endswith("svg")


def lines_of(ax) -> dict[str, list[float]]:
    """Legend label → y values of every labelled line of an axes."""
    return {ln.get_label(): list(ln.get_ydata()) for ln in ax.get_lines()}


def test_plot_puts_es_and_both_nsr_es_of_a_game_in_one_panel(tmp_path) -> None:
    from services.experiments import plot

    for seed in (0, 1):
        fake_run(tmp_path, "Frostbite", "es", "lid", seed, [1.0 + seed, 2.0])
        fake_run(tmp_path, "Frostbite", "nsr-es", "knn", seed, [3.0, 4.0 + seed])
        fake_run(tmp_path, "Frostbite", "nsr-es", "lid", seed, [5.0, 6.0 * (1 + seed)])
    fig = plot.plot_scores(analysis.load_groups([tmp_path]), "eval_return", 50)
    (ax,) = fig.axes
    assert ax.get_title(loc="left") == "Frostbite: ES vs NSR-ES (KNN) vs NSR-ES (LID)"
    assert lines_of(ax) == {
        "ES (2 runs)": [1.5, 2.0],
        "NSR-ES (KNN) k=10 (2 runs)": [3.0, 4.5],
        "NSR-ES (LID) k=10 (2 runs)": [5.0, 9.0],
    }
    assert [t.get_text() for t in ax.get_legend().get_texts()] == list(lines_of(ax))
    fig.canvas.draw()
    legend, box = ax.get_legend().get_window_extent(), ax.get_window_extent()
    assert legend.x0 >= box.x1, "the legend sits on the data"
    assert legend.x1 <= fig.bbox.x1 and legend.y0 >= fig.bbox.y0, "the legend is clipped"
    plot._pyplot().close(fig)


def test_twelve_groups_look_unlike_each_other_and_their_title_fits(tmp_path) -> None:
    """After 10 groups the colours came round again (the 11th as blue as the 1st), and a
    long list of methods over axes a wide legend narrows ran off the figure."""
    from services.experiments import plot
    from services.experiments.maze_figure import run_colours

    arms = [("es", "lid")] + [(a, kind) for a in ("ns-es", "nsr-es", "nsra-es")
                              for kind in ("knn", "lid", "hybrid")]  # fmt: skip
    for algorithm, kind in arms:
        fake_run(tmp_path, "Frostbite", algorithm, kind, 0, [1.0, 2.0])
    for sigma in (0.03, 0.04):  # a field in the label: 'sigma=0.03 lid_clip=False'
        run = fake_run(tmp_path / str(sigma), "Frostbite", "nsr-es", "lid", 0, [1.0, 2.0])
        config = load_config(run / "config.toml", {"strategy.sigma": sigma,
                                                   "novelty.lid_clip": False})  # fmt: skip
        RunFiles(run).create(config)
        run.rename(tmp_path / f"{run.name}-{sigma}")
        run.parent.rmdir()
    groups = analysis.load_groups([tmp_path])
    assert "NSR-ES (LID) k=10 lid_clip=False sigma=0.03 (1 run)" in [
        f"{g.short_label} (1 run)" for g in groups
    ]
    fig = plot.plot_scores(groups, "eval_return", 50)
    (ax,) = fig.axes
    looks = [(ln.get_color(), ln.get_linestyle()) for ln in ax.get_lines()]
    assert len(looks) == 12 and len(set(looks)) == 12
    assert looks[:10] == [(f"#{c}", "-") for c in ("1f77b4", "ff7f0e", "2ca02c", "d62728",
        "9467bd", "8c564b", "e377c2", "7f7f7f", "bcbd22", "17becf")]  # fmt: skip
    fig.canvas.draw()
    title = ax.title if ax.get_title() else ax._left_title
    box = title.get_window_extent()
    assert fig.bbox.x0 <= box.x0 and box.x1 <= fig.bbox.x1, "the title runs off the figure"
    plot._pyplot().close(fig)
    assert len(set(run_colours(30))) == 30 and run_colours(3) == ["C0", "C1", "C2"]


def test_plot_titles_es_and_nsra_es_by_their_algorithm_and_has_no_empty_panel(tmp_path) -> None:
    from services.experiments import plot

    fake_run(tmp_path, "Frostbite", "es", "lid", 0, [1.0, 2.0])
    fake_run(tmp_path, "Seaquest", "nsra-es", "hybrid", 0, [1.0, 2.0])
    fake_run(tmp_path, "Alien", "nsr-es", "knn", 0, [1.0, 2.0])
    groups = analysis.load_groups([tmp_path])
    fig = plot.plot_scores(groups, "eval_return", 50)
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert titles == ["Alien: NSR-ES (KNN)", "Frostbite: ES", "Seaquest: NSRA-ES (hybrid)"]
    assert [list(lines_of(ax)) for ax in fig.axes] == [
        ["NSR-ES (KNN) k=10 (1 run)"],
        ["ES (1 run)"],
        ["NSRA-ES (hybrid) k=10 (1 run)"],
    ]
    novelty = plot.plot_novelty(groups, 50)
    assert [ax.get_title() for ax in novelty.axes] == [
        "Alien NSR-ES (KNN) k=10: 1 run",
        "Frostbite ES: 1 run",
        "Seaquest NSRA-ES (hybrid) k=10: 1 run",
    ]
    assert all(ax.get_legend() is None for ax in novelty.axes) and novelty.legends
    plot._pyplot().close(fig)
    plot._pyplot().close(novelty)


def test_plot_column_option_and_its_old_name(capsys) -> None:
    parse = cli.build_parser("plot").parse_args
    assert parse(["plot", "r"]).column == "eval_return"
    assert parse(["plot", "r", "--column", "return_max"]).column == "return_max"
    assert parse(["plot", "r", "--score", "return_mean"]).column == "return_mean"
    with pytest.raises(SystemExit):
        nsres(capsys, "plot", "--help")
    helptext = capsys.readouterr().out
    assert "--column {eval_return," in helptext and "--score" not in helptext


def test_score_band_and_novelty_curves_hold_the_csv_numbers(runs) -> None:
    groups = analysis.group_runs(analysis.find_runs([runs["sweep"], *runs["lid"]]))
    assert [(g.novelty, len(g.runs)) for g in groups] == [("knn", 2), ("lid", 2)]
    for group, paths in zip(groups, (runs["knn"], runs["lid"]), strict=True):
        scores = np.array([column(p, "eval_return") for p in paths])
        band = analysis.score_band(group, "eval_return")
        assert band.generation.tolist() == [0, 1, 2]
        assert band.mean.tolist() == scores.mean(axis=0).tolist()
        assert band.low.tolist() == scores.min(axis=0).tolist()
        assert band.high.tolist() == scores.max(axis=0).tolist()
        _, knn, lid = analysis.novelty_curves(group)
        raw = np.array([column(p, "knn_mean") for p in paths]).mean(axis=0)
        assert knn == pytest.approx((raw - raw.min()) / (raw.max() - raw.min()), rel=1e-12)
        assert min(lid) == 0.0 and max(lid) == 1.0


# --- report ---------------------------------------------------------------------------


def test_report_csv_holds_the_metrics_numbers(runs, capsys) -> None:
    paths = [str(runs["sweep"]), *map(str, runs["lid"])]
    code, stdout, _ = nsres(capsys, "report", *paths, "--format", "csv", "--threshold", "12")
    assert code == 0
    rows = list(csv.DictReader(io.StringIO(stdout)))
    assert [r["novelty"] for r in rows] == ["knn", "lid"]
    for row, group in zip(rows, (runs["knn"], runs["lid"]), strict=True):
        scores = [column(p, "eval_return") for p in group]
        assert float(row["max_score"]) == max(max(s) for s in scores)
        assert math.isclose(
            float(row["mean_score"]), statistics.fmean(v for s in scores for v in s)
        )
        assert float(row["final_score"]) == statistics.fmean(s[-1] for s in scores)
        reach = [next((g + 1 for g, v in enumerate(s) if v >= 12), None) for s in scores]
        reached = [r for r in reach if r is not None]
        assert row["first_reach"] == (str(min(reached)) if reached else "")
        assert int(row["runs_reaching"]) == len(reached)
        assert float(row["success_rate"]) == len(reached) / len(scores)
        median = statistics.median(reached) if reached else None
        assert (float(row["median_reach"]) if row["median_reach"] else None) == median
        knn = [
            statistics.fmean(v) for v in zip(*(column(p, "knn_mean") for p in group), strict=True)
        ]
        assert math.isclose(float(row["knn_mean"]), statistics.fmean(knn))
        assert (int(row["runs"]), int(row["generations"]), int(row["k"])) == (2, 3, 10)


def test_report_markdown_defaults_to_cartpoles_solved_return(runs, capsys) -> None:
    """CartPole's runs play its whole 500-step episode: the default threshold is its own."""
    code, stdout, _ = nsres(capsys, "report", str(runs["sweep"]), *map(str, runs["lid"]))
    assert code == 0
    lines = stdout.splitlines()
    assert lines[0].startswith("| group |") and "generations to 475 |" in lines[0]
    assert "Threshold 475 (CartPole-v1's reward_threshold)." in lines[-1]
    assert lines[1].startswith("| --- |")
    knn_line = next(line for line in lines if line.startswith("| CartPole-v1 NSR-ES (KNN) k=10 |"))
    best = max(max(column(p, "eval_return")) for p in runs["knn"])
    assert knn_line.split(" | ")[3] == f"{best:.4g}"


def hand_made_report_runs(root: Path) -> None:
    """NSR-ES (LID) runs reaching 5 after 2, 3 and 6 generations and one never; ES never."""
    for seed, scores in enumerate(
        [[0, 5, 5, 5, 5, 5], [0, 1, 6, 2, 2, 2], [0, 0, 0, 0, 0, 9], [1, 1, 1, 1, 1, 1]]
    ):
        fake_run(root, "Frostbite", "nsr-es", "lid", seed, [float(v) for v in scores])
    for seed in (0, 1):
        fake_run(root, "Frostbite", "es", "knn", seed, [0.0, 4.0, 4.9, 1.0, 2.0, 3.0])


def test_report_success_rate_and_median_generations_on_hand_made_runs(capsys, tmp_path) -> None:
    hand_made_report_runs(tmp_path)
    code, stdout, _ = nsres(capsys, "report", str(tmp_path), "--format", "csv", "--threshold", "5")
    assert code == 0
    es, lid = csv.DictReader(io.StringIO(stdout))
    assert (es["group"], es["algorithm"], es["novelty"]) == ("Frostbite ES", "es", "")
    assert (es["runs_reaching"], es["success_rate"], es["median_reach"]) == ("0", "0.0", "")
    assert es["first_reach"] == ""
    assert (lid["group"], lid["runs_reaching"], lid["success_rate"]) == (
        "Frostbite NSR-ES (LID) k=10",
        "3",
        "0.75",
    )
    assert (lid["median_reach"], lid["first_reach"]) == ("3.0", "2")
    code, text, _ = nsres(capsys, "report", str(tmp_path), "--threshold", "5")
    head, _, es_line, lid_line = (
        [c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()[:4]
    )
    assert dict(zip(head, es_line, strict=True))["success rate"] == "0%"
    assert dict(zip(head, es_line, strict=True))["median generations to 5"] == "–"
    cells = dict(zip(head, lid_line, strict=True))
    assert (cells["success rate"], cells["median generations to 5"]) == ("75%", "3")
    assert cells["fewest generations to 5"] == "2" and "success rate is runs reaching" in text


def test_report_defaults_to_the_median_of_the_maxima_where_the_env_has_no_threshold(
    capsys, tmp_path
) -> None:
    hand_made_report_runs(tmp_path)  # Frostbite: maxima 5, 6, 9, 1 and 4.9, 4.9
    code, stdout, _ = nsres(capsys, "report", str(tmp_path))
    assert code == 0 and "| median generations to 4.95 |" in stdout
    assert "Threshold 4.95 (median of the runs' maxima)." in stdout


def test_report_threshold_option_and_its_old_name(capsys, tmp_path) -> None:
    hand_made_report_runs(tmp_path)
    _, new, _ = nsres(capsys, "report", str(tmp_path), "--threshold", "9")
    _, old, _ = nsres(capsys, "report", str(tmp_path), "--score", "9")
    assert new == old and "runs reaching 9" in new and "Threshold 9 (given)" in new
    with pytest.raises(SystemExit):
        nsres(capsys, "report", "--help")
    helptext = capsys.readouterr().out
    assert "--threshold X" in helptext and "--score" not in helptext


# --- eval and replay ------------------------------------------------------------------


def independent_returns(run: Path, seeds: list[int]) -> list[tuple[float, int]]:
    """(return, length) of best.pt's best parent on each seed, straight from the Evaluator."""
    config = RunFiles(run).load_config()
    state, _ = load_checkpoint(run / "checkpoints" / "best.pt")
    theta = max(state.parents, key=lambda p: p.eval_return).theta
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    evaluator = Evaluator(config, reference_batch(config), noise)
    results = [evaluator.evaluate(theta, Task(0, 0, 0, s), 0.02) for s in seeds]
    return [(r.episode_return, r.length) for r in results]


def test_eval_reports_mean_max_std_of_distinct_seeds(runs, capsys) -> None:
    run = runs["frostbite"]
    code, stdout, _ = nsres(capsys, "eval", str(run), "--episodes", "3", "--seed", "5", "--json")
    assert code == 0
    report = json.loads(stdout)
    expected = independent_returns(run, [5, 6, 7])
    returns = [r for r, _ in expected]
    assert report["seeds"] == [5, 6, 7]
    assert report["returns"] == returns and report["lengths"] == [n for _, n in expected]
    assert report["mean"] == statistics.fmean(returns)
    assert report["max"] == max(returns)
    assert math.isclose(report["std"], statistics.pstdev(returns), abs_tol=1e-12)
    code, text, _ = nsres(capsys, "eval", str(run), "--episodes", "3", "--seed", "5")
    assert f"max {max(returns):.6g}" in text and "seeds 5..7" in text


def test_eval_works_for_non_atari_runs(runs, capsys) -> None:
    run = runs["knn"][1]
    code, stdout, _ = nsres(capsys, "eval", str(run), "--episodes", "2", "--json")
    assert code == 0
    assert json.loads(stdout)["returns"] == [r for r, _ in independent_returns(run, [0, 1])]


def test_replay_writes_a_playable_video_of_the_eval_episode(runs, capsys, tmp_path) -> None:
    run = runs["frostbite"]
    ((ret, length),) = independent_returns(run, [6])
    video = tmp_path / "episode.mp4"
    code, stdout, _ = nsres(capsys, "replay", str(run), "--seed", "6", "--out", str(video))
    assert code == 0
    assert f"return {ret:g} in {length} steps" in stdout
    capture = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == length + 1  # the screen after reset and after every step
    assert frames[0].shape == (210 * 2 + 24, 160 * 2, 3)
    code, stdout, _ = nsres(capsys, "eval", str(run), "--episodes", "1", "--seed", "6")
    assert f"return mean {ret:.6g}" in stdout


def test_replay_gif_and_default_name_carry_the_return(runs, capsys, tmp_path) -> None:
    run = runs["frostbite"]
    ((ret, length),) = independent_returns(run, [0])
    gif = tmp_path / "episode.gif"
    code, _, _ = nsres(
        capsys, "replay", str(run), "--out", str(gif), "--scale", "1", "--every", "2"
    )
    assert code == 0
    with Image.open(gif) as image:
        assert image.n_frames == (length + 2) // 2 and image.size == (160, 210 + 24)
    code, stdout, _ = nsres(capsys, "replay", str(run))
    assert code == 0
    written = Path(stdout.split("wrote ")[1].split(" (")[0])
    assert written.exists() and written.parent == run / "replays"
    assert written.name.startswith("best-p") and written.name.endswith(f"-seed0-return{ret:g}.mp4")


def test_replay_of_cartpole_draws_it_with_pygame_or_names_what_is_missing(runs, capsys) -> None:
    """gymnasium draws CartPole with pygame, which nsres does not depend on."""
    code, stdout, stderr = nsres(capsys, "replay", str(runs["knn"][0]))
    if importlib.util.find_spec("pygame") is None:
        assert code == 2 and not (runs["knn"][0] / "replays").exists()
        assert stderr.startswith("nsres replay: env 'CartPole-v1' cannot draw its frames: pygame")
    else:
        assert code == 0 and "wrote " in stdout


def test_replay_and_eval_refuse_what_is_not_a_run_or_a_checkpoint(runs, tmp_path, capsys) -> None:
    garbage = tmp_path / "ckpt.bin"
    garbage.write_text("garbage")
    for tool in ("replay", "eval"):
        with pytest.raises(SystemExit) as refused:
            cli.main([tool, str(garbage)])
        assert refused.value.code == 2  # a usage error, as for plot and report
        assert re.match(rf"^nsres {tool}: .*ckpt.bin: not a run folder", capsys.readouterr().err)
    with pytest.raises(SystemExit) as refused:
        cli.main(["eval", str(runs["knn"][0]), "--checkpoint", str(garbage)])
    assert refused.value.code == 2
    message = capsys.readouterr().err
    assert "is damaged or not a checkpoint: torch.load (weights_only) refused" in message
    assert message.count("\n") == 1  # one line


# --- analysis details -----------------------------------------------------------------


def test_minmax_first_reach_and_int_lists() -> None:
    assert analysis.minmax(np.array([2.0, 4.0, 3.0])).tolist() == [0.0, 1.0, 0.5]
    assert analysis.minmax(np.array([5.0, 5.0])).tolist() == [0.0, 0.0]
    scaled = analysis.minmax(np.array([1.0, np.nan, 3.0]))
    assert scaled[0] == 0.0 and np.isnan(scaled[1]) and scaled[2] == 1.0
    assert analysis.first_reach(np.array([1.0, 5.0, 9.0]), 5.0) == 2
    assert analysis.first_reach(np.array([1.0, 2.0]), 5.0) is None
    assert sweeps.parse_int_list("0-2,5,1", "--seeds") == [0, 1, 2, 5]
    with pytest.raises(ValueError, match="--k"):
        sweeps.parse_int_list("10,x", "--k")


def test_groups_ignore_seed_and_labels_tell_apart_what_differs(runs) -> None:
    base = RunFiles(runs["lid"][0]).load_config()
    other = base.replace(**{"run.seed": 9, "run.run_id": "x"})
    assert analysis.group_key(base) == analysis.group_key(other)
    longer = base.replace(**{"run.generations": 7})
    labels = analysis._labels([base, longer])
    assert labels == [
        "CartPole-v1 NSR-ES (LID) k=10 generations=3",
        "CartPole-v1 NSR-ES (LID) k=10 generations=7",
    ]


def test_run_status(tmp_path, runs) -> None:
    assert sweeps.run_status(tmp_path / "none", 3) == sweeps.RunStatus.NEW
    done = runs["lid"][0]
    assert sweeps.run_status(done, 3) == sweeps.RunStatus.DONE
    assert sweeps.run_status(done, 4) == sweeps.RunStatus.PARTIAL


# --- TensorBoard ----------------------------------------------------------------------


def test_tensorboard_asked_but_missing_fails_at_start_naming_the_fix(
    capsys, monkeypatch, tmp_path
) -> None:
    for name in list(sys.modules):
        if name == "tensorboard" or name.startswith(("tensorboard.", "torch.utils.tensorboard")):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import raises ImportError
    argv = ["run", "--tensorboard", "--generations", "1", "--out-dir", str(tmp_path)]
    code, _, stderr = nsres(capsys, *argv)
    assert code == 2 and "pip install 'nsres[tensorboard]'" in stderr


def test_tensorboard_scalars_equal_the_metrics(runs) -> None:
    assert has_tensorboard(), "tensorboard is missing: pip install -e '.[test]' installs it"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = runs["knn"][0]
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    for tag, name in (("eval/return", "eval_return"), ("novelty/lid_mean", "lid_mean")):
        scalars = events.Scalars(tag)
        assert [s.step for s in scalars] == [0, 1, 2]
        assert [s.value for s in scalars] == pytest.approx(column(run, name), rel=1e-6)


# --- resume (last: it rewinds a sweep run and lets the sweep finish it again) ----------


def test_sweep_again_skips_finished_runs_and_resumes_an_interrupted_one(runs, capsys) -> None:
    # An interrupted run: the checkpoint of an earlier generation and only the rows before it.
    # Its best.pt is that checkpoint, so the rewound seed is one whose best came before the end.
    bests = {p: load_checkpoint(p / "checkpoints" / "best.pt")[0] for p in runs["knn"]}
    early = [p for p in runs["knn"] if bests[p].generation < 3]
    assert early, "both seeds' best checkpoints are their last: pick other seeds"
    rewound = early[-1]
    (finished,) = [p for p in runs["knn"] if p != rewound]
    best = bests[rewound]
    before = {p: (p / "metrics.csv").read_bytes() for p in runs["knn"]}
    mtime = (finished / "metrics.csv").stat().st_mtime_ns
    shutil.copy(rewound / "checkpoints" / "best.pt", rewound / "checkpoints" / "latest.pt")
    RunFiles(rewound).truncate_metrics(best.generation)
    code, _, _ = nsres(capsys, *sweep_argv(runs["sweep"]))
    assert code == 0
    summary = read_csv(runs["sweep"] / "cp-knn-sweep.csv")
    assert [r["status"] for r in summary] == [
        "done" if p == finished else "resumed" for p in runs["knn"]
    ]
    assert (finished / "metrics.csv").read_bytes() == before[finished]
    assert (finished / "metrics.csv").stat().st_mtime_ns == mtime

    def deterministic(data: bytes) -> list[dict[str, str]]:
        rows = csv.DictReader(io.StringIO(data.decode()))
        return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]

    again = (rewound / "metrics.csv").read_bytes()
    assert deterministic(again) == deterministic(before[rewound])


def test_plot_to_an_unwritable_folder_is_one_line(runs, capsys) -> None:
    code, _, err = nsres(capsys, "plot", str(runs["lid"][0]), "--out", "/proc/nsres-no-such/x")
    assert code == 1 and "nsres plot: cannot write the figures to --out /proc/nsres-no-such" in err


@pytest.mark.parametrize("tool", ["plot", "report"])
def test_plot_and_report_refuse_folders_without_runs_or_metrics(
    tool, runs, capsys, tmp_path
) -> None:
    code, _, err = nsres(capsys, tool, str(tmp_path / "nothing"))
    assert code == 2 and f"nsres {tool}:" in err and "not a run folder" in err
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    shutil.copy(runs["lid"][0] / "config.toml", fresh / "config.toml")
    code, _, err = nsres(capsys, tool, str(fresh))
    assert code == 2 and f"nsres {tool}: none of these runs has a metrics row yet" in err


@pytest.mark.parametrize("tool", ["plot", "report"])
def test_a_config_toml_that_is_not_a_runs_is_named_in_one_line(tool, capsys, tmp_path) -> None:
    other = tmp_path / "folders" / "containerd"
    other.mkdir(parents=True)
    (other / "config.toml").write_text("version = 2\n[plugins]\n")  # another program's
    code, _, err = nsres(capsys, tool, str(tmp_path / "folders"))
    assert code == 2 and f"nsres {tool}: {other / 'config.toml'}: unknown config field" in err
    (other / "config.toml").write_text("not = [toml")
    code, _, err = nsres(capsys, tool, str(other))
    assert code == 2 and f"nsres {tool}: {other / 'config.toml'}: " in err
    assert "Traceback" not in err
