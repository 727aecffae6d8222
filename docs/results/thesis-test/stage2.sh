#!/usr/bin/env bash
# Stage 2 of PLAN.md on its own: run.sh's two_arms commands, unchanged, from the frozen clone.
# It exists because the machine was replaced on 2026-12-24 and the runs folder went with it;
# run.sh on an empty runs folder would replay stage 1 (about 15 h). Stage 1's metrics.csv and
# config.toml are committed in runs/, and copied into OUT_DIR so that analyse.py reads them;
# nsres sweep never touches them (the run ids differ). On a new machine:
#   git clone -q REPO /var/tmp/nsres-thesis-test/src && git -C .../src checkout 3d30a80
#   python3 -m venv /var/tmp/nsres-thesis-test/venv && . /var/tmp/nsres-thesis-test/venv/bin/activate
#   pip install torch==2.13.0 && pip install -c constraints.txt -e /var/tmp/nsres-thesis-test/src
#   cp docs/results/thesis-test/stage2.sh /var/tmp/nsres-thesis-test/
#   cp -r docs/results/thesis-test/runs/thesis-frostbite-lid-k10-s[0-4] /var/tmp/nsres-thesis-test/runs/
#   cd /var/tmp/nsres-thesis-test && nohup nice -n 10 bash stage2.sh >> run.log 2>&1 &
# (resume.sh, beside this file, does all of these that are not done yet.)
# Resumable like run.sh: finished runs are skipped, an interrupted one resumes from its
# checkpoint.
set -euo pipefail
cd /var/tmp/nsres-thesis-test/src
out=/var/tmp/nsres-thesis-test/runs
here=docs/results/thesis-test
run() {  # run PRESET GENERATIONS SEED: run.sh's run
  nsres sweep --preset "$1" --seeds "$3" --generations "$2" --set run.eval_episodes=10 \
    --name "thesis-$1" --out-dir "$out"
}
next="$(python3 "$here/analyse.py" decide "$out")"
echo "analyse.py decide: $next"
[ "$next" = frostbite-knn ] || { echo "stage 2 is not the plan's next stage" >&2; exit 1; }
for seed in 0 1 2 3 4; do run frostbite-knn 20 "$seed"; done
for seed in 5 6 7 8 9 10 11 12 13 14; do run frostbite-lid 20 "$seed"; run frostbite-knn 20 "$seed"; done
python3 "$here/analyse.py" table "$out" --out "$out/analysis.md" || true
echo "the plan's runs are done"
