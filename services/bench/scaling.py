"""Scaling: ``scaling_2_workers``.

Episodes/s of real ``nsres run``-style generations (router, archive, master and worker
processes) with 2 workers against 1, the runs in a symmetric order (ABBA; 2, 1, 2 with
--quick), every run the same experiment.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from services.bench.harness import service, stop_all, wait_exit
from services.bench.report import BenchSettings, Figure, at_least
from services.processes import router

if TYPE_CHECKING:
    from common.config import Config

log = logging.getLogger("nsres.bench")


def _scaling_config(settings: BenchSettings, workers: int, repeat: int) -> Config:
    """A small Frostbite run: the same tasks for every worker count and repeat."""
    from common.config import load_config

    overrides = {
        "run.generations": 2,
        **settings.scaling,
        "strategy.noise_table_size": 4_000_000,
        "run.seed": 3,
        "run.out_dir": str(settings.root / "runs"),
        "run.run_id": f"bench-scaling-{workers}-{repeat}-{os.getpid()}",
    }
    return load_config("quickstart", overrides)


def run_cluster(config: Config, workers: int, root: Path) -> list[dict]:
    """Router, archive, master and workers as real processes; the master's metrics rows."""
    from common.storage.runfiles import RunFiles, to_toml

    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    logs = root / "logs" / config.run.run_id
    logs.mkdir(parents=True, exist_ok=True)
    preset = logs / "config.toml"
    preset.write_text(to_toml(config.to_dict()))
    run = ["--run", config.run.run_id]
    with router() as endpoint:
        procs = [
            service(
                "archive", endpoint, [*run, "--data-dir", config.run.out_dir], logs / "archive.log"
            )
        ]
        procs += [
            service(
                "worker", endpoint, [*run, "--worker-id", f"bench-{i}"], logs / f"worker-{i}.log"
            )
            for i in range(workers)
        ]
        master = service(
            "master", endpoint, ["--config", str(preset), "--no-progress"], logs / "master.log"
        )
        try:
            wait_exit(master, 600, "the benchmark master", logs / "master.log")
        finally:
            stop_all([master, *procs])
    return [{key: float(value) for key, value in row.items()} for row in files.read_metrics()]


def measure_scaling(settings: BenchSettings) -> list[Figure]:
    """Episodes/s of the generations with 2 workers against 1, runs in a symmetric order.

    Every run is the same experiment, so every generation plays the same episodes whatever
    the worker count; each count's rate pools all its generations (episodes over wall time).
    """
    episodes: dict[int, float] = {}
    wall: dict[int, float] = {}
    for repeat, workers in enumerate(settings.scaling_order):
        config = _scaling_config(settings, workers, repeat)
        rows = run_cluster(config, workers, settings.root)
        per_generation = config.strategy.population + config.run.eval_episodes
        episodes[workers] = episodes.get(workers, 0.0) + per_generation * len(rows)
        wall[workers] = wall.get(workers, 0.0) + sum(row["wall_s"] for row in rows)
        log.info(
            "scaling: %d worker(s): %s episodes/s by generation",
            workers,
            ", ".join(f"{per_generation / row['wall_s']:.2f}" for row in rows),
        )
    rates = {workers: episodes[workers] / wall[workers] for workers in episodes}
    goal, met = at_least(rates[2] / rates[1], 1.8)
    return [
        Figure(
            "scaling_2_workers",
            rates[2],
            rates[1],
            "episodes/s",
            "the same generations with 1 worker (runs in order "
            + ", ".join(map(str, settings.scaling_order))
            + ")",
            goal,
            met,
        )
    ]
