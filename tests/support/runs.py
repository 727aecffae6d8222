"""Run folders for the analysis and tool tests: hand-made, or written by an in-process run
as the master writes them."""

from __future__ import annotations

import csv
from pathlib import Path

from common.config import Config, load_config
from common.storage.checkpoint import save_checkpoint
from common.storage.runfiles import RunFiles


def fake_run(
    root: Path, env: str, algorithm: str, kind: str, seed: int, scores: list[float], k: int = 10
) -> Path:
    """A run folder ``<env>-<algorithm>-<kind>-k<k>-s<seed>`` under root: the quickstart
    config with these fields, written as a real run writes it, and a metrics.csv written here
    with the csv module, one row per score (eval_return) with made-up novelty means."""
    run_id = f"{env}-{algorithm}-{kind}-k{k}-s{seed}"
    overrides = {
        "env.id": env,
        "strategy.algorithm": algorithm,
        "novelty.kind": kind,
        "novelty.k": k,
        "run.seed": seed,
        "run.run_id": run_id,
        "run.out_dir": str(root),
    }
    files = RunFiles(root / run_id)
    files.create(load_config("quickstart", overrides))
    with open(files.metrics_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["generation", "eval_return", "knn_mean", "lid_mean"])
        for g, score in enumerate(scores):
            writer.writerow([g, score, 10.0 - g, 2.0 + (g % 2)])
    return files.root


def local_run(config: Config) -> Path:
    """Run config in-process (``common.local.run_local``) and write its run folder as the
    master does: config, metrics, the latest and the best checkpoint."""
    from common.local import run_local

    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    files.create(config)

    def record(state, metrics: dict) -> None:
        files.append_metrics(metrics)
        save_checkpoint(files.latest, state, {"run": config.run.run_id})
        if metrics["eval_return"] >= state.best_return or not files.best.exists():
            extra = {"parent": metrics["parent"], "eval_return": metrics["eval_return"]}
            save_checkpoint(files.best, state, extra)

    run_local(config, record)
    return files.root
