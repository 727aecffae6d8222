#!/usr/bin/env bash
# The maze table of docs/results/maze/README.md: six arms × seeds 0–4 with nsres sweep, then
# the table (nsres report for success; make_table.py for coverage, spread and the figure).
# Resumable, like every nsres sweep.
#   bash docs/results/maze/sweep.sh [OUT_DIR]   (default /var/tmp/nsres-runs/maze)
set -euo pipefail
out="${1:-/var/tmp/nsres-runs/maze}"
here="$(cd "$(dirname "$0")" && pwd)"
start=$(date +%s)
for arm in maze-es maze-ns-es-knn maze-nsr-es-knn maze-ns-es-lid maze-nsr-es-lid maze-nsr-es-hybrid; do
  nsres sweep --preset "$arm" --seeds 0-4 --out-dir "$out" --name "$arm"
done
echo "sweep wall time: $(( $(date +%s) - start )) s"
nsres report "$out" --threshold 7.25   # the return of an episode that ends at the goal's edge
python "$here/make_table.py" --runs "$out" --copy
