"""Part B of PLAN.md: the maze's twelve arms on seeds 100-129, in-process, and their table.

    python maze.py run   OUT_DIR    # resumable: finished runs are skipped, a partial one redone
    python maze.py table OUT_DIR [--out FILE]   # the plan's table and tests (needs scipy)

Each run is ``run_local`` (the same generations as the services) of its arm's preset with the
arm's overrides and the seed, in ``OUT_DIR/<arm>-s<seed>/`` with its config.toml, metrics.csv
and archive. A run counts once its metrics.csv has all 60 generations.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from common.analysis import maze as qd
from common.analysis.stats import clopper_pearson, fisher_p
from common.config import load_config
from common.local import run_local
from common.storage.archive import Archive
from common.storage.runfiles import RunFiles

TRAJECTORY = {"novelty.bc": "env-trajectory", "novelty.trajectory_points": 10}
NO_CLIP = {"novelty.lid_clip": False}
ARMS: dict[str, tuple[str, str, dict[str, object]]] = {
    # arm: (label, preset, overrides), numbered as in PLAN.md
    "es": ("1 ES", "maze-es", {}),
    "ns-knn": ("2 NS-ES (KNN)", "maze-ns-es-knn", {}),
    "nsr-knn": ("3 NSR-ES (KNN)", "maze-nsr-es-knn", {}),
    "ns-lid": ("4 NS-ES (LID)", "maze-ns-es-lid", {}),
    "nsr-lid": ("5 NSR-ES (LID)", "maze-nsr-es-lid", {}),
    "nsr-hybrid": ("6 NSR-ES (hybrid)", "maze-nsr-es-hybrid", {}),
    "ns-lid-noclip": ("7 NS-ES (LID, no clip)", "maze-ns-es-lid", NO_CLIP),
    "nsr-lid-noclip": ("8 NSR-ES (LID, no clip)", "maze-nsr-es-lid", NO_CLIP),
    "ns-knn-traj": ("9 NS-ES (KNN, trajectory)", "maze-ns-es-knn", TRAJECTORY),
    "ns-lid-traj": ("10 NS-ES (LID, trajectory)", "maze-ns-es-lid", TRAJECTORY),
    "nsr-knn-traj": ("11 NSR-ES (KNN, trajectory)", "maze-nsr-es-knn", TRAJECTORY),
    "nsr-lid-traj": ("12 NSR-ES (LID, trajectory)", "maze-nsr-es-lid", TRAJECTORY),
}
SEEDS = range(100, 130)
GENERATIONS = 60
PRIMARY = [("ns-knn", "ns-lid"), ("nsr-knn", "nsr-lid"), ("ns-knn-traj", "ns-lid-traj"),
           ("nsr-knn-traj", "nsr-lid-traj")]  # fmt: skip
EXPLORATORY = [("ns-lid", "ns-lid-noclip"), ("nsr-lid", "nsr-lid-noclip")]
ALPHA = 0.05


def finished(folder: Path) -> bool:
    """Whether the run in folder has every generation's metrics row."""
    return len(RunFiles(folder).read_metrics()) >= GENERATIONS


def run_one(out: Path, arm: str, seed: int) -> None:
    """One run of the plan, from scratch (a partial one is removed first)."""
    _, preset, overrides = ARMS[arm]
    run_id = f"{arm}-s{seed}"
    folder = out / run_id
    if folder.exists():
        shutil.rmtree(folder)
    config = load_config(preset, {**overrides, "run.seed": seed, "run.run_id": run_id,
                                  "run.out_dir": str(out)})  # fmt: skip
    assert config.run.generations == GENERATIONS, config.run.generations
    files = RunFiles(folder)
    files.create(config)
    archive = Archive(files.archive_dir)
    try:
        run_local(config, lambda _state, metrics: files.append_metrics(metrics), archive)
    finally:
        archive.close()


def run_all(out: Path) -> None:
    """Every run of the plan not finished yet, seed by seed so a partial sweep is balanced."""
    out.mkdir(parents=True, exist_ok=True)
    for seed in SEEDS:
        for arm in ARMS:
            if not finished(out / f"{arm}-s{seed}"):
                print(f"running {arm} seed {seed}", flush=True)
                run_one(out, arm, seed)


def holm(pvalues: list[float]) -> list[bool]:
    """Holm's step-down rejections at ALPHA, in the order of pvalues."""
    order = sorted(range(len(pvalues)), key=lambda i: pvalues[i])
    reject = [False] * len(pvalues)
    for rank, i in enumerate(order):
        if pvalues[i] > ALPHA / (len(pvalues) - rank):
            break
        reject[i] = True
    return reject


def table(out: Path) -> str:
    """The plan's per-arm table, its tests against ES, and the KNN-against-LID family."""
    summaries = {
        arm: [qd.summarise_run(out / f"{arm}-s{s}") for s in SEEDS if finished(out / f"{arm}-s{s}")]
        for arm in ARMS
    }
    counts = {arm: (sum(r.success for r in runs), len(runs)) for arm, runs in summaries.items()}
    es = counts["es"]
    lines = [
        "| arm | reached the goal | 95 % CI (exact) | Fisher p vs ES | median generations |"
        " coverage (mean ± sd) | spread (mean ± sd) |",
        "|---|---:|---|---:|---:|---|---|",
    ]
    for arm, runs in summaries.items():
        if not runs:
            continue
        x, n = counts[arm]
        low, high = clopper_pearson(x, n)
        stats = qd.summarise_arm(runs)
        median = "–" if not x else f"{stats['median_generations']:g}"
        p = "–" if arm == "es" else f"{fisher_p(x, n, *es):.3g}"
        lines.append(
            f"| {ARMS[arm][0]} | {x}/{n} | [{low:.2f}, {high:.2f}] | {p} | {median} |"
            f" {stats['coverage_mean']:.3f} ± {stats['coverage_sd']:.3f} |"
            f" {stats['spread_mean']:.2f} ± {stats['spread_sd']:.2f} |"
        )
    lines += ["", "KNN against LID, the primary family (two-sided Fisher exact, Holm at 0.05):", ""]
    family = [fisher_p(*counts[a], *counts[b]) for a, b in PRIMARY]
    for (a, b), p, rejected in zip(PRIMARY, family, holm(family), strict=True):
        verdict = "differ" if rejected else "not shown to differ"
        lines.append(f"- {ARMS[a][0]} {counts[a][0]}/{counts[a][1]} against {ARMS[b][0]}"
                     f" {counts[b][0]}/{counts[b][1]}: p = {p:.3g}; {verdict}")  # fmt: skip
    lines += ["", "Exploratory (raw p): the clip against no clip:", ""]
    for a, b in EXPLORATORY:
        p = fisher_p(*counts[a], *counts[b])
        lines.append(f"- {ARMS[a][0]} {counts[a][0]}/{counts[a][1]} against {ARMS[b][0]}"
                     f" {counts[b][0]}/{counts[b][1]}: p = {p:.3g}")  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["run", "table"])
    parser.add_argument("out", type=Path)
    parser.add_argument("--out", dest="file", type=Path)
    args = parser.parse_args()
    if args.what == "run":
        run_all(args.out)
        return
    text = table(args.out)
    if args.file:
        args.file.write_text(text)
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
