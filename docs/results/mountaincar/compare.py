"""MountainCar-v0 at the README's budget: which algorithms reach the flag, with and without
the observation scaling (env.scale_observations), over 10 seeds.

    python docs/results/mountaincar/compare.py > docs/results/mountaincar/compare.csv

Each row is one in-process run (common.local.run_local's loop): population 20, 8
generations, an MLP with one hidden layer of 16, KNN novelty on the final (x, v), η 0.05,
l2 0. "reached" means some episode of the run (training or evaluation) got to the flag.
"""

from __future__ import annotations

import csv
import itertools
import sys

from common.config import load_config
from common.local import run_local

BUDGET = {
    "env.id": "MountainCar-v0",
    "env.timestep_limit": 200,
    "strategy.population": 20,
    "strategy.meta_population": 1,
    "policy.hidden": [16],
    "strategy.learning_rate": 0.05,
    "strategy.l2": 0.0,
    "novelty.kind": "knn",
    "strategy.noise_table_size": 100_000,
    "run.generations": 8,
}


def reached_flag(algorithm: str, sigma: float, scale: bool, seed: int) -> tuple[bool, int]:
    """Whether any episode reached the flag, and the first generation that had one."""
    cfg = load_config(
        None,
        {
            **BUDGET,
            "strategy.algorithm": algorithm,
            "strategy.sigma": sigma,
            "env.scale_observations": scale,
            "run.seed": seed,
        },
    )
    best: list[float] = []
    run_local(cfg, lambda _s, m: best.append(max(m["return_max"], m["eval_return"])))
    first = next((g for g, b in enumerate(best) if b > -200.0), -1)
    return first >= 0, first


def main() -> None:
    """One CSV row per run."""
    out = csv.writer(sys.stdout, lineterminator="\n")
    out.writerow(["algorithm", "sigma", "scale_observations", "seed", "reached", "generation"])
    grid = itertools.product((True, False), (0.1, 0.3), ("es", "ns-es", "nsr-es"), range(10))
    for scale, sigma, algorithm, seed in grid:
        reached, first = reached_flag(algorithm, sigma, scale, seed)
        out.writerow([algorithm, sigma, scale, seed, reached, first if reached else ""])
        sys.stdout.flush()


if __name__ == "__main__":
    main()
