"""``nsres sweep``: one preset over seeds and values of k, resumable (thesis §5.3.1–5.3.2).

    nsres sweep --preset frostbite-lid --seeds 0-4 [--k 10,20,30] [--workers N] [--out-dir runs]
                [--name NAME] [--generations N] [--set section.field=value ...] [--tensorboard]

Each (k, seed) is one ``nsres run``-style launch (``services.launcher.launch``) with run id
``<name>-k<k>-s<seed>`` (name: the preset's by default), so running the same sweep again
skips the runs whose metrics cover every generation, resumes the interrupted ones from
their last checkpoint, and starts the rest. A run folder whose config differs from the one
asked for is refused rather than mixed in. The summary, one row per run, goes to
``<out-dir>/<name>-sweep.csv``; ``nsres report <out-dir>`` and ``nsres plot <out-dir>`` compare.
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import sys
from pathlib import Path

import numpy as np

from common.analysis import load_run
from common.config import Config, ConfigError, load_config, parse_overrides
from common.runfiles import RunFiles
from common.sweeps import (
    RunStatus,
    config_difference,
    parse_int_list,
    run_status,
    sweep_configs,
)

log = logging.getLogger("nsres.sweep")

SUMMARY_FIELDS = [
    "run_id",
    "env",
    "novelty",
    "k",
    "seed",
    "status",
    "exit_code",
    "generations",
    "max_eval_return",
    "mean_eval_return",
    "final_eval_return",
    "best_eval_return",
    "max_return",
    "knn_mean",
    "lid_mean",
    "wall_s",
]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres sweep."""
    parser.add_argument("--preset", default="quickstart", help="preset name or TOML file")
    parser.add_argument("--seeds", default="0,1,2,3,4", help="e.g. 0,1,2 or 0-4 (default: 0-4)")
    parser.add_argument(
        "--k", help="values of novelty.k, e.g. 10,20,30 (default: the preset's own k)"
    )
    parser.add_argument("--workers", help="workers per run (default: one per core)")
    parser.add_argument("--out-dir", default="runs", help="folder of the runs (default: runs)")
    parser.add_argument("--name", help="run id prefix (default: the preset's name)")
    parser.add_argument("--generations", type=int, help="shortcut for --set run.generations=N")
    parser.add_argument(
        "--tensorboard", action="store_true", help="TensorBoard scalars in every run folder"
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field in every run",
    )


def base_config(args: argparse.Namespace) -> Config:
    """The preset with --set, --generations and --out-dir applied."""
    overrides: dict[str, object] = dict(parse_overrides(args.overrides))
    if args.generations is not None:
        overrides["run.generations"] = args.generations
    overrides["run.out_dir"] = args.out_dir
    return load_config(args.preset, overrides)


def summary_row(config: Config, status: str, code: int | None) -> dict[str, object]:
    """One sweep summary row from the run folder's metrics (blank where there are none)."""
    row: dict[str, object] = {
        "run_id": config.run.run_id,
        "env": config.env.id,
        "novelty": config.novelty.kind.value,
        "k": config.novelty.k,
        "seed": config.run.seed,
        "status": status,
        "exit_code": "" if code is None else code,
    }
    path = Path(config.run.out_dir) / config.run.run_id
    run = load_run(path) if (path / "config.toml").exists() else None
    if run is None or not run.generations:
        return row | {"generations": 0}
    m = run.metrics
    return row | {
        "generations": run.generations,
        "max_eval_return": float(np.nanmax(m["eval_return"])),
        "mean_eval_return": float(np.nanmean(m["eval_return"])),
        "final_eval_return": float(m["eval_return"][-1]),
        "best_eval_return": float(m["best_eval_return"][-1]),
        "max_return": float(np.nanmax(m["return_max"])),
        "knn_mean": float(np.nanmean(m["knn_mean"])),
        "lid_mean": float(np.nanmean(m["lid_mean"])),
        "wall_s": float(np.nansum(m["wall_s"])),
    }


def write_summary(path: Path, rows: list[dict[str, object]]) -> None:
    """The sweep summary CSV (rewritten whole after every run)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def run_one(
    config: Config, workers: int, log_format: str, log_level: str, tensorboard: bool = False
) -> tuple[str, int]:
    """Skip, resume or start one run; returns (what happened, exit code)."""
    from services.launcher import launch

    files = RunFiles(Path(config.run.out_dir) / config.run.run_id)
    status = run_status(files.root, config.run.generations)
    if files.config_path.exists():
        difference = config_difference(files.load_config(), config)
        if difference is not None:
            raise ConfigError(
                f"{files.root} holds another experiment ({difference}); use another --out-dir"
                " or --name"
            )
    if status == RunStatus.DONE:
        log.info("sweep: %s is complete; skipped", config.run.run_id)
        return "done", 0
    if status == RunStatus.NEW and files.metrics_path.exists():
        files.truncate_metrics(0)  # rows from before any checkpoint are redone from scratch
    resume = status == RunStatus.PARTIAL
    log.info("sweep: %s %s", "resuming" if resume else "starting", config.run.run_id)
    code = launch(
        config,
        workers,
        resume=resume,
        log_format=log_format,
        log_level=log_level,
        tensorboard=tensorboard,
    )
    return ("resumed" if resume else "ran") if code == 0 else "failed", code


def run(args: argparse.Namespace) -> int:
    """Run every (k, seed) of the sweep, writing the summary as it goes."""
    if args.tensorboard:
        from services.master.main import require_tensorboard

        require_tensorboard()
    return _sweep(args)


def sweep_ks(args: argparse.Namespace, base: Config) -> list[int]:
    """The values of novelty.k to sweep: --k's list, or the preset's own k."""
    return parse_int_list(args.k, "--k") if args.k else [base.novelty.k]


def _sweep(args: argparse.Namespace) -> int:
    """The sweep itself."""
    base = base_config(args)
    try:
        seeds = parse_int_list(args.seeds, "--seeds")
        ks = sweep_ks(args, base)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    workers = int(args.workers) if args.workers else (os.cpu_count() or 1)
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    name = args.name or base.preset or "sweep"
    configs = sweep_configs(base, name, seeds, ks)
    summary = Path(args.out_dir) / f"{name}-sweep.csv"
    rows: list[dict[str, object]] = []
    failed = 0
    for index, config in enumerate(configs, 1):
        log.info("sweep %s: run %d of %d: %s", name, index, len(configs), config.run.run_id)
        status, code = run_one(config, workers, args.log_format, args.log_level, args.tensorboard)
        failed += code != 0
        rows.append(summary_row(config, status, code))
        write_summary(summary, rows)
        if code == 130:  # Ctrl-C: stop the sweep; running it again resumes here
            print(f"nsres sweep: interrupted; run it again to resume ({summary})", file=sys.stderr)
            return 130
    for row in rows:
        print(
            f"{row['run_id']}: {row['status']}, {row['generations']} generations,"
            f" max eval return {row.get('max_eval_return', '–')}"
        )
    print(f"summary: {summary}")
    return 1 if failed else 0
