"""The maze table's runs in this process: six arms × seeds 0–4 with ``run_local``.

    python docs/results/maze/local.py OUT_DIR   # resumable: finished runs are skipped

The same runs as ``sweep.sh`` (its run ids, ``<preset>-k5-s<seed>``, and configs), played by
``run_local``, which gives the generations the services give (tests/common/test_local.py
and the cluster tests hold that), about 4× faster on 2 cores. Then, as sweep.sh does:
``nsres report OUT_DIR --threshold 7.25`` and ``python make_table.py --runs OUT_DIR --copy``.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from common.config import load_config
from common.local import run_local
from common.storage.archive import Archive
from common.storage.runfiles import RunFiles

ARMS = ("maze-es", "maze-ns-es-knn", "maze-nsr-es-knn", "maze-ns-es-lid", "maze-nsr-es-lid",
        "maze-nsr-es-hybrid")  # fmt: skip
SEEDS = range(5)


def run_one(out: Path, preset: str, seed: int) -> None:
    """One run from scratch, unless its metrics.csv already has every generation."""
    config = load_config(preset, {"run.seed": seed, "run.out_dir": str(out)})
    config = config.replace(**{"run.run_id": f"{preset}-k{config.novelty.k}-s{seed}"})
    files = RunFiles(out / config.run.run_id)
    if files.metrics_path.exists() and len(files.read_metrics()) == config.run.generations:
        return
    if files.root.exists():
        shutil.rmtree(files.root)
    files.create(config)
    archive = Archive(files.archive_dir)
    try:
        run_local(config, lambda _state, metrics: files.append_metrics(metrics), archive)
    finally:
        archive.close()
    print(f"ran {config.run.run_id}", flush=True)


if __name__ == "__main__":
    for seed in SEEDS:
        for preset in ARMS:
            run_one(Path(sys.argv[1]), preset, seed)
