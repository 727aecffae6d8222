#!/usr/bin/env bash
# The thesis test of PLAN.md, stage by stage, as the plan fixes it. Resumable: run it again and
# finished runs are skipped, an interrupted one resumes from its last checkpoint. Start it from
# a frozen clone of the plan's commit, outside the work tree (PLAN.md, "Running it"):
#   nohup nice -n 10 bash docs/results/thesis-test/run.sh OUT_DIR > OUT_DIR.log 2>&1 &
set -euo pipefail
out="${1:?usage: run.sh OUT_DIR}"
here="$(cd "$(dirname "$0")" && pwd)"
mkdir -p "$out"

run() {  # run PRESET GENERATIONS SEED
  nsres sweep --preset "$1" --seeds "$3" --generations "$2" --set run.eval_episodes=10 \
    --name "thesis-$1" --out-dir "$out"
}
decide() { python3 "$here/analyse.py" decide "$out"; }
two_arms() {  # two_arms GAME GENERATIONS: KNN seeds 0-4, then seeds 5-14 of both arms in turn
  for seed in 0 1 2 3 4; do run "$1-knn" "$2" "$seed"; done
  for seed in 5 6 7 8 9 10 11 12 13 14; do run "$1-lid" "$2" "$seed"; run "$1-knn" "$2" "$seed"; done
}

# Stage 1: Frostbite, LID, seeds 0-4.
for seed in 0 1 2 3 4; do run frostbite-lid 20 "$seed"; done
next="$(decide)"
echo "after stage 1: $next"
if [ "$next" = frostbite-knn ]; then
  two_arms frostbite 20                       # stage 2
else
  for seed in 0 1 2 3 4; do run alien-lid 10 "$seed"; done   # stage 1 rejected: Alien
  next="$(decide)"
  echo "after Alien: $next"
  if [ "$next" = alien-knn ]; then two_arms alien 10; fi
fi
python3 "$here/analyse.py" table "$out" --out "$out/analysis.md" || true
echo "the plan's runs are done"
