"""Grouping, labels and the comparison rows of common.analysis.runs, on hand-made run folders.

Each run folder holds a config.toml written as a real run writes it and a small metrics.csv
written here with the csv module, holding only the columns the analysis reads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.analysis import runs as analysis
from tests.support.runs import fake_run


def groups_of(root: Path) -> list[analysis.Group]:
    """The groups of every run folder under root."""
    return analysis.load_groups([root])


def test_es_runs_of_any_novelty_kind_are_one_es_group(tmp_path) -> None:
    fake_run(tmp_path, "Frostbite", "es", "lid", 0, [1.0, 2.0])
    fake_run(tmp_path, "Frostbite", "es", "knn", 1, [3.0, 4.0])
    (group,) = groups_of(tmp_path)
    assert (group.label, group.method, group.algorithm) == ("Frostbite ES", "ES", "es")
    assert group.novelty is None and len(group.runs) == 2
    assert "LID" not in group.label and "KNN" not in group.label


def test_labels_name_the_algorithm_and_the_novelty_that_drives_it(tmp_path) -> None:
    for algorithm, kind in [("nsra-es", "hybrid"), ("ns-es", "knn"), ("nsr-es", "lid")]:
        fake_run(tmp_path, "Seaquest", algorithm, kind, 0, [1.0])
    fake_run(tmp_path, "Seaquest", "es", "hybrid", 0, [1.0])
    labels = [g.label for g in groups_of(tmp_path)]
    assert labels == [
        "Seaquest ES",
        "Seaquest NS-ES (KNN) k=10",
        "Seaquest NSR-ES (LID) k=10",
        "Seaquest NSRA-ES (hybrid) k=10",
    ]
    assert [g.short_label for g in groups_of(tmp_path)][-1] == "NSRA-ES (hybrid) k=10"


def test_groups_that_differ_only_in_k_keep_their_algorithm_in_the_label(tmp_path) -> None:
    for k in (10, 20):
        fake_run(tmp_path, "Alien", "nsr-es", "knn", 0, [1.0], k=k)
    assert [g.label for g in groups_of(tmp_path)] == [
        "Alien NSR-ES (KNN) k=10",
        "Alien NSR-ES (KNN) k=20",
    ]


def test_novelty_search_runs_of_different_kinds_stay_apart(tmp_path) -> None:
    fake_run(tmp_path, "Frostbite", "nsr-es", "knn", 0, [1.0])
    fake_run(tmp_path, "Frostbite", "nsr-es", "lid", 0, [1.0])
    assert [g.novelty for g in groups_of(tmp_path)] == ["knn", "lid"]


def test_summary_counts_success_rate_and_median_generations_to_the_threshold(tmp_path) -> None:
    # Generations to reach 5 (row g counts g + 1): 2, 3, 6 and never.
    for seed, scores in enumerate(
        [[0, 5, 5, 5, 5, 5], [0, 1, 6, 2, 2, 2], [0, 0, 0, 0, 0, 9], [1, 1, 1, 1, 1, 1]]
    ):
        fake_run(tmp_path, "Frostbite", "nsr-es", "lid", seed, [float(s) for s in scores])
    for seed in (0, 1):
        fake_run(tmp_path, "Frostbite", "es", "knn", seed, [0.0, 1.0, 4.0, 2.0, 3.0, 4.9])
    es, lid = (analysis.summarise(g, "eval_return", 5.0) for g in groups_of(tmp_path))
    assert (lid.runs, lid.runs_reaching, lid.success_rate) == (4, 3, 0.75)
    assert (lid.median_reach, lid.first_reach) == (3.0, 2)
    assert (es.runs, es.runs_reaching, es.success_rate) == (2, 0, 0.0)
    assert es.median_reach is None and es.first_reach is None
    assert (es.algorithm, es.novelty, lid.algorithm, lid.novelty) == ("es", None, "nsr-es", "lid")


def test_median_of_an_even_number_of_reaching_runs_is_the_midpoint(tmp_path) -> None:
    fake_run(tmp_path, "Alien", "nsr-es", "knn", 0, [9.0, 9.0, 9.0, 9.0])
    fake_run(tmp_path, "Alien", "nsr-es", "knn", 1, [0.0, 0.0, 0.0, 9.0])
    (summary,) = (analysis.summarise(g, "eval_return", 9.0) for g in groups_of(tmp_path))
    assert (summary.median_reach, summary.first_reach, summary.success_rate) == (2.5, 1, 1.0)


def test_summary_table_shows_rates_in_percent_and_missing_reaches_as_a_dash(tmp_path) -> None:
    fake_run(tmp_path, "Alien", "nsr-es", "knn", 0, [9.0, 9.0])
    fake_run(tmp_path, "Alien", "nsr-es", "knn", 1, [0.0, 0.0])
    fake_run(tmp_path, "Alien", "es", "lid", 0, [0.0, 0.0])
    summaries = [analysis.summarise(g, "eval_return", 9.0) for g in groups_of(tmp_path)]
    head, es, knn = analysis.summary_table(summaries)
    cell = dict(zip(head, knn, strict=True))
    assert cell["success rate"] == "50%" and cell["median generations to 9"] == "1"
    assert cell["fewest generations to 9"] == "1" and cell["runs reaching 9"] == "1"
    cell = dict(zip(head, es, strict=True))
    assert (cell["group"], cell["success rate"], cell["median generations to 9"]) == (
        "Alien ES",
        "0%",
        "–",
    )
    machine = analysis.summary_table(summaries, machine=True)
    rows = [dict(zip(machine[0], r, strict=True)) for r in machine[1:]]
    assert [(r["algorithm"], r["novelty"]) for r in rows] == [("es", ""), ("nsr-es", "knn")]
    assert [(r["success_rate"], r["median_reach"]) for r in rows] == [("0.0", ""), ("0.5", "1.0")]


def test_score_band_is_mean_min_and_max_over_the_runs(tmp_path) -> None:
    fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0, 4.0])
    fake_run(tmp_path, "Alien", "es", "lid", 1, [3.0, 2.0])
    band = analysis.score_band(groups_of(tmp_path)[0])
    assert band.mean.tolist() == [2.0, 3.0]
    assert (band.low.tolist(), band.high.tolist()) == ([1.0, 2.0], [3.0, 4.0])
    assert np.array_equal(band.generation, [0, 1])


def test_a_folder_without_metrics_rows_is_refused(tmp_path) -> None:
    fake_run(tmp_path, "Alien", "es", "lid", 0, [])
    with pytest.raises(ValueError, match="none of these runs has a metrics row yet"):
        groups_of(tmp_path)


def test_runs_left_out_are_named(tmp_path, caplog, monkeypatch) -> None:
    """A run without rows beside one with rows, and a folder of runs that may not be looked
    into, were left out without a word; the error named no run."""
    good = fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0])
    empty = fake_run(tmp_path, "Alien", "es", "lid", 1, [])
    (group,) = analysis.load_groups([good, empty])
    assert len(group.runs) == 1
    assert f"run folder {empty} has no metrics row yet: left out" in caplog.text
    with pytest.raises(ValueError) as raised:
        analysis.load_groups([empty])
    assert str(raised.value) == f"none of these runs has a metrics row yet: {empty}"
    shut = tmp_path / "Alien-es-lid-k10-s2"
    shut.mkdir()  # as root, chmod 000 cannot shut it: a stat that fails stands in
    exists = Path.exists

    def denied(path: Path) -> bool:
        if path.parent == shut:
            raise PermissionError(13, "Permission denied", str(path))
        return exists(path)

    monkeypatch.setattr(Path, "exists", denied)
    assert len(groups_of(tmp_path)[0].runs) == 1
    assert f"{shut}: cannot look into it (Permission denied): left out" in caplog.text


def test_a_run_folder_named_twice_is_one_run_of_its_group(tmp_path, caplog) -> None:
    first = fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0, 2.0])
    fake_run(tmp_path, "Alien", "es", "lid", 1, [3.0, 4.0])
    again = tmp_path / ".." / tmp_path.name / first.name  # the same folder, spelt otherwise
    runs = analysis.find_runs([tmp_path, first, again])
    assert sorted(r.config.run.seed for r in runs) == [0, 1]
    (group,) = analysis.group_runs(runs)
    assert analysis.summarise(group, "eval_return", 3.0).mean_score == 2.5  # not 2.2
    assert f"run folder {first} is named twice: counted once" in caplog.text
    assert f"run folder {first} is named twice (as {again} too)" in caplog.text


def test_a_copy_of_a_run_is_named_and_counted_once(tmp_path, capsys) -> None:
    """r-s1 and its copy r-s1.bak (the same run id and seed) are one run, not two repeats."""
    import shutil

    from services import cli

    fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0, 2.0])
    first = fake_run(tmp_path, "Alien", "es", "lid", 1, [3.0, 4.0])
    copy = first.with_name(first.name + ".bak")
    shutil.copytree(first, copy)
    (group,) = groups_of(tmp_path)
    assert [r.path for r in group.runs] == [tmp_path / "Alien-es-lid-k10-s0", first]
    assert analysis.summarise(group, "eval_return", 3.0).mean_score == 2.5  # not 2.83
    assert group.copies == ((first, copy),)
    assert group.copied() == (
        f"Alien ES: {copy} is a copy of {first} (the same run id and seed): each run counted"
        " once, the copy left out"
    )
    assert cli.main(["report", str(tmp_path), "--format", "csv"]) == 0
    out, err = capsys.readouterr()
    assert f"nsres report: warning: {group.copied()}\n" in err
    assert out.splitlines()[1].split(",")[1] == "2"  # runs
    shutil.rmtree(first)  # the copy alone is the run, with no warning
    (group,) = groups_of(tmp_path)
    assert [r.path for r in group.runs][1] == copy and group.copied() is None


def test_rows_that_do_not_start_at_generation_0_are_refused(tmp_path) -> None:
    """generations-to-threshold counts rows from generation 0: later rows alone would
    give every run a head start."""
    run = fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0, 2.0, 3.0])
    metrics = run / "metrics.csv"
    header, _, _, *rest = metrics.read_text().splitlines(keepends=True)
    metrics.write_text("".join([header, *rest]))
    with pytest.raises(ValueError, match="its first row is generation 2: the rows of generation"
                       " 0–1 are missing"):  # fmt: skip
        analysis.load_run(run)


def test_a_run_without_a_column_the_caller_needs_is_named(tmp_path) -> None:
    fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0, 2.0])
    run = fake_run(tmp_path, "Alien", "es", "lid", 1, [3.0, 4.0])
    (run / "metrics.csv").write_text("generation,knn_mean,lid_mean\n0,1.0,1.0\n1,1.0,1.0\n")
    assert len(analysis.load_groups([tmp_path])[0].runs) == 2  # no column asked for
    with pytest.raises(ValueError, match=f"^{run / 'metrics.csv'} has no eval_return column"):
        analysis.load_groups([tmp_path], ("eval_return", "knn_mean"))


def test_the_default_threshold_leaves_out_runs_without_a_score(tmp_path) -> None:
    fake_run(tmp_path, "Alien", "es", "lid", 0, [1.0, 5.0])
    fake_run(tmp_path, "Alien", "es", "lid", 1, [3.0, 2.0])
    fake_run(tmp_path, "Alien", "es", "lid", 2, [float("nan")] * 2)
    assert analysis.default_threshold(groups_of(tmp_path)) == 4.0  # median of 5 and 3, not NaN
    fake_run(tmp_path, "Alien", "nsr-es", "lid", 0, [float("nan")] * 2)
    with pytest.raises(ValueError, match="no run has a score in eval_return: its cells are all"):
        analysis.default_threshold(groups_of(tmp_path)[1:])


def maze_run(root: Path, seed: int, scores: list[float], limit: int = 60) -> None:
    """A hand-made run of the maze (``maze-es``) with this timestep limit."""
    import csv

    from common.config import load_config
    from common.storage.runfiles import RunFiles

    run_id = f"maze-s{seed}-t{limit}"
    overrides = {"run.seed": seed, "run.run_id": run_id, "env.timestep_limit": limit}
    files = RunFiles(root / run_id)
    files.create(load_config("maze-es", overrides))
    with open(files.metrics_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["generation", "eval_return", "knn_mean", "lid_mean"])
        writer.writerows([g, score, 1.0, 1.0] for g, score in enumerate(scores))


def test_the_threshold_is_the_envs_own_solved_return_where_it_has_one(tmp_path) -> None:
    """A report of maze runs counted runs reaching the median of their maxima, not the goal."""
    maze_run(tmp_path / "maze", 0, [1.0, 7.3])
    maze_run(tmp_path / "maze", 1, [2.0, 3.0])
    maze = groups_of(tmp_path / "maze")
    assert analysis.env_threshold(maze) == (7.25, "nsres/HardMaze-v0's reward_threshold")
    assert analysis.threshold_for(maze) == (7.25, "nsres/HardMaze-v0's reward_threshold")
    assert analysis.summarise(maze[0], "eval_return", 7.25).runs_reaching == 1
    maze_run(tmp_path / "short", 0, [1.0, 3.0], limit=30)  # the goal may be out of reach
    short = groups_of(tmp_path / "short")
    assert analysis.env_threshold(short) is None
    assert analysis.threshold_for(short) == (3.0, "median of the runs' maxima")
    fake_run(tmp_path / "cartpole", "CartPole-v1", "nsr-es", "lid", 0, [9.0])  # 1,000 steps
    assert analysis.env_threshold(groups_of(tmp_path / "cartpole"))[0] == 475.0
    fake_run(tmp_path / "atari", "Frostbite", "nsr-es", "lid", 0, [9.0, 4.0])  # no spec
    assert analysis.threshold_for(groups_of(tmp_path / "atari"))[0] == 9.0
    mixed = [*maze, *groups_of(tmp_path / "cartpole")]  # two envs: no one env's threshold
    assert analysis.env_threshold(mixed) is None


def test_each_env_has_its_own_default_threshold_whatever_else_is_reported(tmp_path, capsys) -> None:
    """Atari runs beside a maze run pooled their maxima into one median that judged the maze
    too, and adding a game moved another game's success count."""
    from services import cli

    maze_run(tmp_path / "maze", 0, [1.0, 7.3])
    maze_run(tmp_path / "maze", 1, [2.0, 3.0])
    fake_run(tmp_path / "atari", "Frostbite", "es", "lid", 0, [9.0, 200.0])
    fake_run(tmp_path / "atari", "Frostbite", "es", "lid", 1, [9.0, 240.0])
    both = groups_of(tmp_path / "atari") + groups_of(tmp_path / "maze")
    assert analysis.env_thresholds(both) == {
        "Frostbite": (220.0, "median of the runs' maxima"),
        "nsres/HardMaze-v0": (7.25, "nsres/HardMaze-v0's reward_threshold"),
    }
    assert cli.main(["report", str(tmp_path / "atari"), str(tmp_path / "maze")]) == 0
    out, err = capsys.readouterr()
    table = [line.split(" | ") for line in out.splitlines() if line.startswith("| ")]
    head = table[0]
    assert "runs reaching threshold" in head and err == ""
    rows = {r[0].removeprefix("| "): dict(zip(head, r, strict=True)) for r in table[2:]}
    assert rows["Frostbite ES"]["threshold"] == "220"
    assert rows["nsres/HardMaze-v0 ES"]["threshold"] == "7.25"
    assert rows["nsres/HardMaze-v0 ES"]["runs reaching threshold"] == "1"  # not 0 at 220
    assert "Thresholds, each env's own: Frostbite 220 (median of the runs' maxima)," in out
    assert cli.main(["report", str(tmp_path / "maze"), "--format", "csv"]) == 0
    alone = capsys.readouterr().out.splitlines()[1]
    assert cli.main(["report", str(tmp_path / "maze"), str(tmp_path / "atari"), "--format",
                     "csv"]) == 0  # fmt: skip
    assert alone in capsys.readouterr().out.splitlines()  # the maze row is unmoved
    assert (
        cli.main(["report", str(tmp_path / "atari"), str(tmp_path / "maze"), "--threshold=5"]) == 0
    )
    out, err = capsys.readouterr()
    assert "runs reaching 5 |" in out and "Threshold 5 (given)." in out
    assert err == (
        "nsres report: warning: --threshold applies one score to runs of different games"
        " (Frostbite, nsres/HardMaze-v0); without it, each game has its own\n"
    )


def test_a_group_of_runs_made_by_different_nsres_versions_is_named(tmp_path, capsys) -> None:
    """0.3.0's results differ from 0.2.0's, and a group mixing them said nothing."""
    from common.version import version
    from services import cli

    for seed in (0, 1, 2):
        fake_run(tmp_path, "Frostbite", "nsr-es", "lid", seed, [1.0, 2.0])
    (group,) = groups_of(tmp_path)
    assert group.mixed_code() is None  # one version
    config = tmp_path / "Frostbite-nsr-es-lid-k10-s1" / "config.toml"
    here = f'nsres_version = "{version()}"'
    assert here in config.read_text()
    config.write_text(config.read_text().replace(here, 'nsres_version = "0.2.0"'))
    (group,) = groups_of(tmp_path)
    assert group.mixed_code() == (
        "Frostbite NSR-ES (LID) k=10: its runs were made by different nsres versions (nsres"
        f" 0.2.0: Frostbite-nsr-es-lid-k10-s1; nsres {version()}: Frostbite-nsr-es-lid-k10-s0,"
        " Frostbite-nsr-es-lid-k10-s2), whose results may differ (CHANGELOG.md says which"
        " changes do)"
    )
    assert cli.main(["report", str(tmp_path), "--threshold", "2"]) == 0
    assert f"nsres report: warning: {group.mixed_code()}\n" in capsys.readouterr().err
    text = config.read_text()  # a config without provenance names no version: no warning
    config.write_text(text[: text.index("[provenance]")])
    assert groups_of(tmp_path)[0].mixed_code() is None
