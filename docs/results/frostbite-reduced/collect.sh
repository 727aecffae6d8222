#!/usr/bin/env bash
# Copy each finished run's small outputs (metrics.csv, config.toml) and the sweep summaries
# from the sweep folder into docs/results/frostbite-reduced/runs/, then draw the figures and
# the tables from those committed copies (never from checkpoints).
#   bash docs/results/frostbite-reduced/collect.sh [OUT_DIR]
set -euo pipefail
out="${1:-/var/tmp/nsres-runs/frostbite-reduced}"
here="$(cd "$(dirname "$0")" && pwd)"
mkdir -p "$here/runs"
for run in "$out"/frostbite-reduced-*-k10-s*/; do
  id="$(basename "$run")"
  [ -f "$run/metrics.csv" ] || continue
  mkdir -p "$here/runs/$id"
  cp "$run/metrics.csv" "$run/config.toml" "$here/runs/$id/"
done
cp "$out"/*-sweep.csv "$here/" 2>/dev/null || true
nsres plot "$here/runs" --out "$here"
nsres plot "$here/runs" --out "$here/return-max" --column return_max
rm -f "$here"/return-max/novelty.*  # the same figure as "$here"/novelty.*
nsres report "$here/runs" --threshold 3000 > "$here/report-3000.md"
nsres report "$here/runs" > "$here/report.md"
nsres report "$here/runs" --format csv > "$here/report.csv"
nsres report "$here/runs" --column return_max --threshold 1000 > "$here/report-return-max.md"
