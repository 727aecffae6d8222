"""The deceptive maze's runs as numbers: success, coverage and spread (quality diversity).

``coverage`` is the share of a grid's cells holding an archived final position and
``spread`` the mean pairwise distance between them (one final position per archived BC, for
the trajectory BC too), as QDax and pyribs report exploration;
``summarise_run`` reads one run folder and ``summarise_arm`` gives one arm's row.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.episodes.maze import GOAL, SIZE, SUCCESS_RETURN

__all__ = ["RunSummary", "archive_points", "coverage", "spread", "summarise_arm", "summarise_run"]


def coverage(points: np.ndarray, cells: int = 10) -> float:
    """Share of a cells × cells grid over the maze holding at least one point."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if pts.size == 0:
        return 0.0
    index = np.clip((pts / SIZE * cells).astype(np.int64), 0, cells - 1)
    return len({(int(i), int(j)) for i, j in index}) / cells**2


def spread(points: np.ndarray) -> float:
    """Mean pairwise Euclidean distance of the points (0 for fewer than two)."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    n = len(pts)
    if n < 2:
        return 0.0
    dist = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    return float(dist.sum() / (n * (n - 1)))


def archive_points(run_dir: str | Path) -> np.ndarray:
    """The final position (x, y) of every archived BC of a maze run (runs/<id>/archive/), as
    an (n, 2) array, in order: the last two values of a BC, which are the whole final-position
    BC (``env-behaviour``) and the last of a trajectory BC's positions (``env-trajectory``),
    so that coverage and spread count one point per BC whatever the BC. The file is read
    only: a live run's archive is never touched."""
    from common.storage.archive_file import read_bcs

    bcs = read_bcs(Path(run_dir) / "archive" / "archive.bin")
    return np.array([np.asarray(bc, np.float64).reshape(-1)[-2:] for bc in bcs]).reshape(-1, 2)


@dataclass(frozen=True)
class RunSummary:
    """One maze run: did an evaluation reach the goal, when, and how far it explored."""

    run_id: str
    seed: int
    generations: int
    success: bool
    first_success: int | None
    final_distance: float
    coverage: float
    spread: float


def summarise_run(run_dir: str | Path, cells: int = 10) -> RunSummary:
    """Success, generation of the first evaluation at the goal, coverage and spread of a run."""
    from common.storage.runfiles import RunFiles

    run_dir = Path(run_dir)
    config = RunFiles(run_dir).load_config()
    with open(run_dir / "metrics.csv", newline="") as f:
        returns = [float(row["eval_return"]) for row in csv.DictReader(f)]
    hits = [g for g, r in enumerate(returns, 1) if r >= SUCCESS_RETURN - 1e-4]
    points = archive_points(run_dir)
    return RunSummary(
        run_id=run_dir.name,
        seed=config.run.seed,
        generations=len(returns),
        success=bool(hits),
        first_success=hits[0] if hits else None,
        final_distance=math.hypot(points[-1][0] - GOAL[0], points[-1][1] - GOAL[1])
        if len(points)
        else math.nan,
        coverage=coverage(points, cells),
        spread=spread(points),
    )


def summarise_arm(runs: Sequence[RunSummary]) -> dict[str, Any]:
    """One arm's row: success rate, median generations to the goal, coverage and spread."""
    firsts = sorted(r.first_success for r in runs if r.first_success is not None)
    cover = np.array([r.coverage for r in runs])
    spreads = np.array([r.spread for r in runs])
    return {
        "runs": len(runs),
        "successes": len(firsts),
        "success_rate": len(firsts) / len(runs) if runs else math.nan,
        "median_generations": float(np.median(firsts)) if firsts else math.nan,
        "generations_to_goal": firsts,
        "coverage_mean": float(cover.mean()) if runs else math.nan,
        "coverage_sd": float(cover.std(ddof=1)) if len(runs) > 1 else math.nan,
        "spread_mean": float(spreads.mean()) if runs else math.nan,
        "spread_sd": float(spreads.std(ddof=1)) if len(runs) > 1 else math.nan,
        "seeds": sorted(r.seed for r in runs),
    }
