"""The tiny budgets of the process tests: runs that take seconds, as configs or flags."""

from __future__ import annotations

from pathlib import Path

from common.config import Config, load_config

TINY_ATARI = {
    "env.id": "Frostbite",
    "env.timestep_limit": 60,
    "strategy.population": 8,
    "strategy.noise_table_size": 2_000_000,
    "run.generations": 2,
    "run.seed": 7,
}
"""Two generations of 8 short Frostbite episodes: a cluster's default run."""

CARTPOLE = [
    "--set", "env.id=CartPole-v1",
    "--set", "strategy.population=10",
    "--set", "strategy.noise_table_size=100000",
    "--set", "run.generations=2",
]  # fmt: skip
"""Master overrides of a run that takes a few seconds."""


def tiny_config(tmp_path: Path, run_id: str, **overrides: object) -> Config:
    """The tiny Atari config with its run folder in tmp_path (``a__b`` keys mean ``a.b``)."""
    values = {
        **TINY_ATARI,
        "run.run_id": run_id,
        "run.out_dir": str(tmp_path / "runs"),
        **{k.replace("__", "."): v for k, v in overrides.items()},
    }
    return load_config("quickstart", values)


def tiny_sweep(name: str, novelty: str, seeds: str = "0,1") -> list[str]:
    """``nsres sweep`` options of ``seeds`` × ``novelty`` (e.g. "knn,lid") of a tiny CartPole
    config, 3 generations each: runs ``<name>-<kind>-k10-s<seed>``, summary
    ``<name>-sweep.csv``."""
    return [
        "--preset", "quickstart",
        "--set", "env.id=CartPole-v1",
        "--set", "strategy.population=10",
        "--set", "strategy.noise_table_size=100000",
        "--generations", "3",
        "--seeds", seeds,
        "--novelty", novelty,
        "--name", name,
    ]  # fmt: skip
