"""The maze table and figure from a sweep's run folders (read-only), plus the small files to keep.

    python docs/results/maze/make_table.py [--runs /var/tmp/nsres-runs/maze]
                                           [--out docs/results/maze] [--copy]

For every arm (a maze-* preset), it reads each run's metrics.csv, config.toml and archive
(common.analysis.maze.summarise_run) and writes ``table.md`` (per arm: success rate, median
generations to the goal, coverage and spread with their spread over seeds) and
``final-positions.png`` (walls and every archived final position, one panel per arm).
``--copy`` also copies each run's metrics.csv and config.toml and the sweep CSVs into
``<out>/sweep/``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from common.analysis import maze
from services.experiments.maze_figure import draw

ARMS = {
    "maze-es": "ES",
    "maze-ns-es-knn": "NS-ES (KNN)",
    "maze-nsr-es-knn": "NSR-ES (KNN)",
    "maze-ns-es-lid": "NS-ES (LID)",
    "maze-nsr-es-lid": "NSR-ES (LID)",
    "maze-nsr-es-hybrid": "NSR-ES (hybrid)",
}


def arm_runs(runs: Path, arm: str) -> list[Path]:
    """The run folders of one arm (run ids <arm>-k<k>-s<seed>), by seed."""
    return sorted(p for p in runs.glob(f"{arm}-k*-s*") if (p / "metrics.csv").exists())


def row(label: str, stats: dict) -> str:
    """One markdown table row."""
    gens = ", ".join(map(str, stats["generations_to_goal"])) or "–"
    median = "–" if stats["successes"] == 0 else f"{stats['median_generations']:g}"
    return (
        f"| {label} | {stats['successes']}/{stats['runs']} | {median} ({gens}) |"
        f" {stats['coverage_mean']:.3f} ± {stats['coverage_sd']:.3f} |"
        f" {stats['spread_mean']:.2f} ± {stats['spread_sd']:.2f} |"
        f" {', '.join(map(str, stats['seeds']))} |"
    )


def main() -> None:
    """Summarise, write the table and the figure, optionally copy the small files."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=Path("/var/tmp/nsres-runs/maze"))
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    parser.add_argument("--copy", action="store_true")
    args = parser.parse_args()
    lines = [
        "| arm | reached the goal | median generations (each run's) |"
        " coverage (mean ± sd) | spread (mean ± sd) | seeds |",
        "|---|---|---|---|---|---|",
    ]
    points, per_run = (
        {},
        [
            "| run | first eval at the goal | last eval's final (x, y) | coverage | spread |",
            "|---|---|---|---|---|",
        ],
    )
    for arm, label in ARMS.items():
        folders = arm_runs(args.runs, arm)
        if not folders:
            continue
        summaries = [maze.summarise_run(f) for f in folders]
        lines.append(row(label, maze.summarise_arm(summaries)))
        points[label] = [maze.archive_points(f) for f in folders]
        for summary, pts in zip(summaries, points[label], strict=True):
            per_run.append(
                f"| {summary.run_id} | {summary.first_success or '–'} |"
                f" ({pts[-1][0]:.2f}, {pts[-1][1]:.2f}) | {summary.coverage:.2f} |"
                f" {summary.spread:.2f} |"
            )
    table = "\n".join(lines) + "\n\n" + "\n".join(per_run) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table)
    draw(points, args.out / "final-positions.png")
    print(table)
    if args.copy:
        for arm in ARMS:
            for folder in arm_runs(args.runs, arm):
                target = args.out / "sweep" / folder.name
                target.mkdir(parents=True, exist_ok=True)
                for name in ("metrics.csv", "config.toml"):
                    shutil.copy(folder / name, target / name)
        for sweep in args.runs.glob("maze-*-sweep.csv"):
            shutil.copy(sweep, args.out / "sweep" / sweep.name)


if __name__ == "__main__":
    main()
