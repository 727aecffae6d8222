#!/usr/bin/env bash
# The reduced Frostbite reproduction of docs/results.md: ES, NSR-ES (KNN) and NSR-ES (LID),
# seeds 0–4 (the thesis' five), seed by seed so that a partial sweep compares every arm.
# Resumable: run it again and finished runs are skipped, an interrupted one resumes from its
# checkpoint.
#   bash docs/results/frostbite-reduced/sweep.sh [OUT_DIR]   (default /var/tmp/nsres-runs/frostbite-reduced)
set -euo pipefail
out="${1:-/var/tmp/nsres-runs/frostbite-reduced}"
for seed in 0 1 2 3 4; do
  for arm in es knn lid; do
    nsres sweep --preset "frostbite-reduced-$arm" --seeds "$seed" --out-dir "$out"
  done
done
# The per-preset summaries, each over all five seeds (nothing is re-run).
for arm in es knn lid; do
  nsres sweep --preset "frostbite-reduced-$arm" --seeds 0-4 --out-dir "$out"
done
