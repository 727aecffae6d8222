#!/usr/bin/env bash
# Resume the thesis test's stage 2 on this machine, whatever it still has: lays what is missing
# of stage2.sh's header (the frozen clone of 3d30a80, its venv, stage 1's committed runs, and
# stage2.sh itself) under /var/tmp/nsres-thesis-test, then starts stage2.sh in the background,
# niced, unless it is already running. From a checkout of nsres:
#   bash docs/results/thesis-test/resume.sh
# Idempotent: run it again and it only says where the sweep stands. The runs folder is never
# cleared: finished runs are skipped, an interrupted one resumes from its checkpoint, and a
# run lost with a replaced machine starts over (results.md says when that happened).
set -euo pipefail
repo="$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
base=/var/tmp/nsres-thesis-test
commit=3d30a80
here="$repo/docs/results/thesis-test"
mkdir -p "$base/runs"
if [ ! -d "$base/src/.git" ]; then
  git clone -q "$repo" "$base/src"
fi
if [ "$(git -C "$base/src" rev-parse --short=7 HEAD)" != "$commit" ]; then
  git -C "$base/src" checkout -q "$commit"
fi
if [ -n "$(git -C "$base/src" status --porcelain)" ]; then
  echo "resume.sh: $base/src has changes; the test runs from a clean $commit" >&2
  exit 1
fi
if [ ! -x "$base/venv/bin/nsres" ]; then
  python3 -m venv "$base/venv"
  "$base/venv/bin/pip" install -q torch==2.13.0
  "$base/venv/bin/pip" install -q -c "$repo/constraints.txt" -e "$base/src"
fi
for run in "$here"/runs/*/; do  # stage 1's five runs, which analyse.py decide reads
  [ -e "$base/runs/$(basename "$run")" ] || cp -r "$run" "$base/runs/"
done
if pgrep -f "bash stage2.sh" > /dev/null; then
  # Not copied over now: bash reads a running script as it goes.
  echo "resume.sh: stage2.sh is running already; its log is $base/run.log"
else
  cp "$here/stage2.sh" "$base/stage2.sh"
  # exec: no shell is left between this script and the sweep holding the caller's stdout, so
  # `bash resume.sh | tail` returns at once instead of when the sweep ends.
  (cd "$base" && PATH="$base/venv/bin:$PATH" exec setsid nohup nice -n 10 bash stage2.sh \
    >> run.log 2>&1 < /dev/null) &
  echo "resume.sh: stage2.sh started; its log is $base/run.log"
fi
for run in "$base"/runs/thesis-frostbite-knn-*/ "$base"/runs/thesis-frostbite-lid-*/; do
  [ -f "$run/metrics.csv" ] || continue
  echo "  $(basename "$run"): $(($(wc -l < "$run/metrics.csv") - 1)) of 20 generations"
done
