"""The results pages say what the committed runs give: every report and table they quote is
recomputed here from the runs' own ``metrics.csv``, ``config.toml`` and ``archive.bin``."""

from __future__ import annotations

import csv
import re
import subprocess
import sys
from pathlib import Path

import pytest

from services import cli

ROOT = Path(__file__).resolve().parents[1]
RESULTS = " ".join((ROOT / "docs" / "results.md").read_text().split())
"""docs/results.md with its line breaks as spaces: a quoted figure may wrap."""
REDUCED = ROOT / "docs" / "results" / "frostbite-reduced"
THESIS = ROOT / "docs" / "results" / "thesis-test"


def script(*args: str | Path) -> str:
    """The stdout of ``python ARGS`` (a results script), which must succeed."""
    done = subprocess.run(
        [sys.executable, *map(str, args)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.parametrize(
    ("name", "args"),
    [
        ("report.md", []),
        ("report-3000.md", ["--threshold", "3000"]),
        ("report.csv", ["--format", "csv"]),
        ("report-return-max.md", ["--column", "return_max", "--threshold", "1000"]),
    ],
)
def test_the_reduced_frostbite_reports_are_what_nsres_report_gives_now(
    name: str, args: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["report", str(REDUCED / "runs"), *args]) == 0
    assert capsys.readouterr().out == (REDUCED / name).read_text(), f"re-run collect.sh: {name}"


@pytest.mark.learning
def test_this_code_plays_a_committed_maze_run_again_to_its_metrics(tmp_path: Path) -> None:
    """A committed run is re-created, not only re-read: the thesis test's NSR-ES (KNN) run
    of seed 100, which reached the goal, played again by this code from its config.toml,
    gives its metrics.csv in every column but the timing and fault counters (the code it
    ran at, e74716a, and this one give the same results: nsres warns only that they may
    not)."""
    import nsres
    from common.storage.runfiles import FAULT_FIELDS

    committed = THESIS / "maze" / "runs" / "nsr-knn-s100"
    config = nsres.load_config(committed / "config.toml", {"run.out_dir": str(tmp_path)})
    again = nsres.run_local(config).metrics
    with open(committed / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert max(float(row["eval_return"]) for row in rows) >= 7.25  # it reached the goal
    assert len(again) == len(rows) == config.run.generations
    for generation, (row, played) in enumerate(zip(rows, again, strict=True)):
        for column, value in row.items():
            if column != "wall_s" and column not in FAULT_FIELDS:
                assert float(played[column]) == float(value), (generation, column)


def test_nsres_report_of_the_maze_runs_counts_the_tables_successes(capsys) -> None:
    """With no threshold given, the report counts runs reaching the maze's own solved return
    (7.25, the plan's endpoint), so its success counts are the table's."""
    assert cli.main(["report", str(THESIS / "maze" / "runs"), "--format", "csv"]) == 0
    rows = list(csv.DictReader(capsys.readouterr().out.splitlines()))
    assert len(rows) == 12 and {row["threshold"] for row in rows} == {"7.25"}
    table = (THESIS / "maze" / "table.md").read_text()
    arms = re.findall(r"^\| \d+ [^|]+\| (\d+)/30 \| [^|]+\| [^|]+\| ([\d.]+) \|", table, re.M)
    assert len(arms) == 12  # (successes, median generations) of each arm
    reported = [(int(row["runs_reaching"]), float(row["median_reach"])) for row in rows]
    assert sorted(reported) == sorted((int(x), float(median)) for x, median in arms)


@pytest.mark.process
def test_the_maze_tables_in_results_md_recompute_from_the_committed_runs() -> None:
    out = script(THESIS / "maze.py", "table", THESIS / "maze" / "runs")
    rows = [line for line in out.splitlines() if line.startswith("| ")]
    assert len(rows) == 13  # the header and the 12 arms
    for row in rows:
        assert " ".join(row.split()) in RESULTS, row
    family = re.findall(
        r"^- \d+ .+? (\d+/30) against \d+ .+? (\d+/30): p = (\S+); (\w+)", out, re.M
    )
    assert len(family) == 4  # the lines with a verdict
    for knn, lid, p, verdict in family:  # the primary family, in its table's form
        assert f"| {knn} | {lid} | {float(p):.2g} | {verdict} |" in RESULTS, (knn, lid, p)


@pytest.mark.process
def test_the_thesis_tests_verdict_so_far_is_what_its_analysis_gives() -> None:
    """Each game's H1 line of ``analyse.py table``, as results.md quotes it: "so far" while
    a stage is short of its five runs, and in the page's opening once it has them."""
    out = script(THESIS / "analyse.py", "table", THESIS / "runs")
    found = re.findall(
        r"^- (\w+), H1 .*?: (\d+)/(\d+) breakouts, exact one-sided binomial p = (\S+), 95 %"
        r" upper bound on the rate (\S+):",
        out,
        re.M,
    )
    assert found, out
    opening = RESULTS[: RESULTS.index(" ## ")]
    for game, breakouts, runs, p, bound in found:
        said = f"gives {breakouts}/{runs} breakouts: exact one-sided binomial p = {float(p):g}"
        assert said in RESULTS, game
        assert f"rate {float(bound):.2f}" in RESULTS, game
        folders = list((THESIS / "runs").glob(f"thesis-{game.lower()}-lid-k10-s*"))
        assert len(folders) == int(runs), game
        if int(runs) < 5:
            assert f"({breakouts}/{runs} so far" in opening, game  # the contents line
        else:
            assert f"({breakouts}/{runs} breakouts" in opening, game
            assert f"p = {float(p):.2g}" in opening, game


@pytest.mark.process
def test_the_thesis_tests_quoted_analysis_is_what_analyse_py_prints_now() -> None:
    """results.md quotes ``analyse.py table`` of the committed runs whole, so a run that lands
    (a KNN seed of stage 2) fails this until its rows, its arm and its lines are quoted."""
    out = script(THESIS / "analyse.py", "table", THESIS / "runs")
    page = (ROOT / "docs" / "results.md").read_text()
    command = "`python docs/results/thesis-test/analyse.py table docs/results/thesis-test/runs`"
    assert command in page
    assert page.count("| run | first breakout |") == 1  # one quote, not a stale one beside it
    block = out.strip("\n")
    assert f"\n\n{block}\n" in page, block


def _seed(run: Path) -> int:
    """The seed of a thesis-test run folder ``thesis-<preset>-k10-s<seed>``."""
    return int(run.name.rsplit("-s", 1)[1])


STAGE_2 = sorted(
    [
        *(THESIS / "runs").glob("thesis-frostbite-knn-k10-s*"),
        *(d for d in (THESIS / "runs").glob("thesis-frostbite-lid-k10-s*") if _seed(d) >= 5),
    ],
    key=lambda d: (_seed(d), d.name),
)
"""Stage 2's landed runs: every KNN run, and the LID runs of its added seeds 5-14."""


@pytest.mark.parametrize("run", STAGE_2, ids=[d.name for d in STAGE_2])
def test_each_stage_2_runs_paragraph_is_what_its_metrics_give(run: Path) -> None:
    """Each run of stage 2 that has landed (KNN seeds 0-14, LID seeds 5-14) has its own
    paragraph in results.md, whose figures are its metrics.csv's: a run committed without
    one fails here."""
    arm = "LID" if "-lid-" in run.name else "KNN"
    head = f"**{arm} seed {_seed(run)}**"
    assert head in RESULTS, head
    paragraph = re.split(r" \*\*(?:KNN|LID) seed | Next: ", RESULTS[RESULTS.index(head) :])[0]
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    scores = [float(r["eval_return"]) for r in rows]
    walls = [float(r["wall_s"]) for r in rows]
    said = (
        f"Its evaluation score was {min(scores):.0f}–{max(scores):.0f} in all {len(rows)}"
        f" generations (mean {sum(scores) / len(scores):.1f}, best {max(scores):.0f} at"
        f" generation {scores.index(max(scores))}), and single training episodes reached"
        f" {max(float(r['return_max']) for r in rows):,.0f}."
    )
    assert said in paragraph, said
    steps = sum(int(r["timesteps"]) for r in rows) / 1e6
    cost = f"{steps:.1f} million steps took {sum(walls):,.0f} s of generation time,"
    assert f"{cost} {min(walls):.0f}–{max(walls):.0f} s a generation" in paragraph
    broke = max(scores) >= 1000
    assert ("no breakout" in paragraph) is not broke, paragraph
