"""The pre-registered analysis of docs/results/thesis-test/PLAN.md, fixed before any run.

    python analyse.py decide RUNS_DIR             # which stage the plan runs next (stdlib only)
    python analyse.py table  RUNS_DIR [--out F]   # the plan's tables (needs scipy)

A run folder is ``<RUNS_DIR>/<arm>-k10-s<seed>/`` with the ``metrics.csv`` nsres writes. A run
counts only once it is finished: its metrics.csv has one row per generation of its config
(``run.generations``). The endpoint is the plan's: a run *breaks out* when its ``eval_return``
(the mean of the run.eval_episodes = 10 evaluation episodes of the updated θ) reaches the
threshold at any of its generations.
"""

from __future__ import annotations

import argparse
import csv
import math
import random
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ARMS = {
    # arm (run-id prefix): (game, novelty, generations, threshold)
    "thesis-frostbite-lid": ("Frostbite", "lid", 20, 1000.0),
    "thesis-frostbite-knn": ("Frostbite", "knn", 20, 1000.0),
    "thesis-alien-lid": ("Alien", "lid", 10, 1000.0),
    "thesis-alien-knn": ("Alien", "knn", 10, 1000.0),
}
RUN_RE = re.compile(r"^(?P<arm>.+)-k10-s(?P<seed>\d+)$")
H1_RATE = 0.5  # "typically": a breakout in at least half the runs
ALPHA = 0.05
BOOTSTRAP = 10_000
BOOTSTRAP_SEED = 20261223


@dataclass(frozen=True)
class RunResult:
    arm: str
    seed: int
    scores: list[float]  # eval_return per generation
    best_perturbation: float  # max return_max over the generations
    threshold: float

    @property
    def first_breakout(self) -> int | None:
        """The first generation whose eval_return reaches the threshold (None: never)."""
        return next((g for g, s in enumerate(self.scores) if s >= self.threshold), None)


def finished_runs(runs_dir: Path) -> list[RunResult]:
    """Every finished run of a plan arm under runs_dir, by arm and seed."""
    out = []
    for folder in sorted(runs_dir.iterdir()):
        match = RUN_RE.match(folder.name)
        if not match or match["arm"] not in ARMS or not (folder / "metrics.csv").is_file():
            continue
        _, _, generations, threshold = ARMS[match["arm"]]
        config = tomllib.loads((folder / "config.toml").read_text())
        if config["run"]["generations"] != generations or config["run"]["eval_episodes"] != 10:
            raise SystemExit(f"{folder}: not the plan's settings (generations, eval_episodes)")
        with open(folder / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if len(rows) < generations:
            continue  # still running
        rows = rows[:generations]
        out.append(
            RunResult(
                match["arm"],
                int(match["seed"]),
                [float(r["eval_return"]) for r in rows],
                max(float(r["return_max"]) for r in rows),
                threshold,
            )
        )
    return sorted(out, key=lambda r: (r.arm, r.seed))


def by_arm(runs: list[RunResult], arm: str) -> list[RunResult]:
    return [r for r in runs if r.arm == arm]


def decide(runs: list[RunResult]) -> str:
    """The plan's next stage: 'frostbite-lid', 'frostbite-knn', 'alien-lid', 'alien-knn', 'done'.

    Stage 1 is frostbite-lid seeds 0-4. Any breakout there: frostbite-knn (stage 2). None:
    alien-lid seeds 0-4, and any breakout there: alien-knn. The script that runs the stages
    (run.sh) adds seeds 5-14 to both arms of a stage 2 itself; this only names the stage.
    """
    lid = by_arm(runs, "thesis-frostbite-lid")
    if len([r for r in lid if r.seed < 5]) < 5:
        return "frostbite-lid"
    if any(r.first_breakout is not None for r in lid if r.seed < 5):
        return "frostbite-knn"
    alien = by_arm(runs, "thesis-alien-lid")
    if len([r for r in alien if r.seed < 5]) < 5:
        return "alien-lid"
    if any(r.first_breakout is not None for r in alien if r.seed < 5):
        return "alien-knn"
    return "done"


def clopper_pearson(x: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided interval for a binomial rate."""
    from scipy.stats import beta

    a = (1 - level) / 2
    low = 0.0 if x == 0 else float(beta.ppf(a, x, n - x + 1))
    high = 1.0 if x == n else float(beta.ppf(1 - a, x + 1, n - x))
    return low, high


def upper_bound(x: int, n: int, level: float = 0.95) -> float:
    """Exact one-sided upper confidence bound for a binomial rate."""
    from scipy.stats import beta

    return 1.0 if x == n else float(beta.ppf(level, x + 1, n - x))


def bootstrap_mean(values: list[float]) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean over seeds (fixed resampling seed)."""
    rng = random.Random(BOOTSTRAP_SEED)
    means = sorted(sum(rng.choice(values) for _ in values) / len(values) for _ in range(BOOTSTRAP))
    return means[int(0.025 * BOOTSTRAP)], means[int(0.975 * BOOTSTRAP) - 1]


def _sd(values: list[float]) -> float:
    if len(values) < 2:
        return float("nan")
    m = sum(values) / len(values)
    return math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def table(runs: list[RunResult]) -> str:
    """The plan's per-run and per-arm tables, its tests and its verdicts, as Markdown."""
    from scipy.stats import binomtest, fisher_exact

    lines = ["| run | first breakout | max score | mean score | best perturbation |"]
    lines.append("|---|---:|---:|---:|---:|")
    for r in runs:
        first = "–" if r.first_breakout is None else str(r.first_breakout)
        lines.append(
            f"| {r.arm} s{r.seed} | {first} | {max(r.scores):.1f} | "
            f"{sum(r.scores) / len(r.scores):.1f} | {r.best_perturbation:.0f} |"
        )
    lines += [
        "",
        "| arm | n | breakouts | 95 % CI (exact) | max score: mean ± sd | "
        "mean score: mean ± sd [95 % bootstrap] |",
        "|---|---:|---:|---|---|---|",
    ]
    counts = {}
    for arm in ARMS:
        rs = by_arm(runs, arm)
        if not rs:
            continue
        x, n = sum(r.first_breakout is not None for r in rs), len(rs)
        counts[arm] = (x, n)
        low, high = clopper_pearson(x, n)
        maxes = [max(r.scores) for r in rs]
        means = [sum(r.scores) / len(r.scores) for r in rs]
        blo, bhi = bootstrap_mean(means)
        lines.append(
            f"| {arm} | {n} | {x} | [{low:.3f}, {high:.3f}] | "
            f"{sum(maxes) / n:.1f} ± {_sd(maxes):.1f} | "
            f"{sum(means) / n:.1f} ± {_sd(means):.1f} [{blo:.1f}, {bhi:.1f}] |"
        )
    lines.append("")
    for lid_arm, game in (("thesis-frostbite-lid", "Frostbite"), ("thesis-alien-lid", "Alien")):
        if lid_arm not in counts:
            continue
        x, n = counts[lid_arm]
        p = binomtest(x, n, H1_RATE, alternative="less").pvalue
        verdict = "rejected" if p <= ALPHA else "not rejected"
        lines.append(
            f"- {game}, H1 (LID breakout rate >= {H1_RATE}): {x}/{n} breakouts, exact one-sided "
            f"binomial p = {p:.4f}, 95 % upper bound on the rate {upper_bound(x, n):.3f}: "
            f"H1 {verdict} at alpha = {ALPHA}."
        )
        knn_arm = lid_arm.replace("-lid", "-knn")
        if knn_arm in counts:
            seeds = {r.seed for r in by_arm(runs, lid_arm)} & {
                r.seed for r in by_arm(runs, knn_arm)
            }
            paired = [r for r in runs if r.seed in seeds and r.arm in (lid_arm, knn_arm)]
            a = sum(r.first_breakout is not None for r in paired if r.arm == lid_arm)
            b = sum(r.first_breakout is not None for r in paired if r.arm == knn_arm)
            m = len(seeds)
            p2 = fisher_exact([[a, m - a], [b, m - b]], alternative="greater").pvalue
            lines.append(
                f"- {game}, H2 (LID breaks out more often than KNN), seeds both arms finished "
                f"(n = {m} each): LID {a}/{m}, KNN {b}/{m}, one-sided Fisher exact p = {p2:.4f}."
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["decide", "table"])
    parser.add_argument("runs_dir", type=Path)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    runs = finished_runs(args.runs_dir)
    text = decide(runs) + "\n" if args.what == "decide" else table(runs)
    if args.out:
        args.out.write_text(text)
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
