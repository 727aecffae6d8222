#!/usr/bin/env bash
# The compose test: build the image, validate compose.yaml, run router + archive + master +
# 16 following workers (`--scale worker=16`, NSRES_WORKER_FOLLOW=true) on the tiny preset for
# 2 generations, then a second run on the same workers (archive and master recreated, as
# docs/deploy.md shows); check both run folders in the master's volume, that each of the 16
# workers played episodes in both runs without a restart, and that SIGTERM ends them with
# exit code 0; then `down -v`.
#
# Run as root on a machine that may have no Docker engine yet: it calls
# deploy/docker/setup-engine.sh (docker.io + docker-compose 1.29, starts dockerd) and
# deploy/docker/make-base-image.sh (python:3.11-slim, since Docker Hub is unreachable); both
# are idempotent.  Exits non-zero with a message saying what failed; on failure it dumps the
# stack's logs first.
#
# Env knobs:
#   COMPOSE_TEST_WORKERS   workers to scale to (default 16)
#   COMPOSE_TEST_TIMEOUT   seconds to wait for the run to finish (default 900)
#   COMPOSE_TEST_PROJECT   compose project name (default nsrestest)
#   COMPOSE_TEST_KEEP=1    leave the stack up afterwards (for debugging; `down -v` it yourself)
#   NSRES_IMAGE            image tag to build and run (default nsres:latest)
#   PYTHON                 python with pip, for downloading the torch wheel (default python3)
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
cd "$REPO"

WORKERS=${COMPOSE_TEST_WORKERS:-16}
TIMEOUT=${COMPOSE_TEST_TIMEOUT:-900}
PROJECT=${COMPOSE_TEST_PROJECT:-nsrestest}
KEEP=${COMPOSE_TEST_KEEP:-0}
PYTHON=${PYTHON:-python3}
export NSRES_IMAGE=${NSRES_IMAGE:-nsres:latest}
RUN_ID=compose-test
RUN_ID_2=compose-test-2 # the second run, on the same following workers
PRESET=compose-tiny
GENERATIONS=2 # of configs/compose-tiny.toml
WHEEL_DIR=deploy/build/wheels
# Debian's client, not a newer static CLI that may shadow it in /usr/local/bin.
DOCKER=/usr/bin/docker
[ -x "$DOCKER" ] || DOCKER=docker

T0=$SECONDS
log() { printf 'compose-test [%4ds]: %s\n' "$((SECONDS - T0))" "$*"; }
die() {
  printf 'compose-test [%4ds]: FAILED: %s\n' "$((SECONDS - T0))" "$*" >&2
  exit 1
}
timed() { # timed LABEL CMD...: run CMD, log how long it took
  local label=$1 start=$SECONDS
  shift
  "$@" || die "$label failed (exit $?)"
  log "$label took $((SECONDS - start))s"
}

# --- 1. an engine, the base image, the torch wheel, the image -------------------------------
if [ "$(id -u)" = 0 ]; then
  timed "setup-engine.sh" bash deploy/docker/setup-engine.sh
elif ! "$DOCKER" info >/dev/null 2>&1; then
  die "no Docker engine answers and this is not root, so none can be installed; run as root"
fi
"$DOCKER" info >/dev/null 2>&1 || die "the Docker engine does not answer ($DOCKER info)"
timed "make-base-image.sh" bash deploy/docker/make-base-image.sh

if command -v docker-compose >/dev/null; then
  COMPOSE=(docker-compose)
  version=$(docker-compose version --short)
elif version=$("$DOCKER" compose version --short 2>/dev/null); then
  COMPOSE=("$DOCKER" compose)
else
  die "neither docker-compose nor the docker compose plugin is installed"
fi
COMPOSE+=(-p "$PROJECT" -f compose.yaml)
log "compose: ${COMPOSE[*]} (version $version)"

shopt -s nullglob
wheels=("$WHEEL_DIR"/torch-2.13.0*.whl)
if ((${#wheels[@]} == 0)); then
  log "downloading the CPU torch wheel into $WHEEL_DIR"
  mkdir -p "$WHEEL_DIR"
  timed "pip download torch" "$PYTHON" -m pip download -q torch==2.13.0 --no-deps -d "$WHEEL_DIR"
  wheels=("$WHEEL_DIR"/torch-2.13.0*.whl)
fi
shopt -u nullglob
((${#wheels[@]} == 1)) || die "expected one torch-2.13.0 wheel in $WHEEL_DIR, found ${#wheels[@]}"
case ${wheels[0]##*/} in
  *+cpu-cp311-*) log "torch wheel: ${wheels[0]##*/}" ;;
  *) die "${wheels[0]##*/} is not the CPU build for CPython 3.11 (want torch-2.13.0+cpu-cp311-*)" ;;
esac

log "building $NSRES_IMAGE (cached layers are reused)"
timed "docker build" env DOCKER_BUILDKIT=0 "$DOCKER" build -q -t "$NSRES_IMAGE" .
log "image $NSRES_IMAGE: $("$DOCKER" image inspect -f '{{.Size}}' "$NSRES_IMAGE" |
  awk '{printf "%.0f MB", $1 / 1e6}')"
[ "$("$DOCKER" run --rm --entrypoint id "$NSRES_IMAGE" -u)" != 0 ] || die "the image runs as root"

# --- 2. validate compose.yaml ---------------------------------------------------------------
"${COMPOSE[@]}" config -q || die "compose.yaml does not validate (${COMPOSE[*]} config)"
services=$("${COMPOSE[@]}" config --services | sort | tr '\n' ' ')
[ "$services" = "archive master router worker " ] ||
  die "compose.yaml services are '$services', want archive master router worker"
log "compose.yaml validates: $services"
"${COMPOSE[@]}" -f compose.yaml -f deploy/compose.sweep.yaml config -q ||
  die "compose.yaml with deploy/compose.sweep.yaml does not validate"
log "compose.yaml with deploy/compose.sweep.yaml (a sweep on one pool) validates"

# --- 3. the run ----------------------------------------------------------------------------
free_port() { "$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
export NSRES_PRESET=$PRESET NSRES_RUN_ID=$RUN_ID NSRES_OVERRIDES='' NSRES_RESUME=false
export NSRES_WORKER_FOLLOW=true NSRES_WORKER_RUN='' NSRES_WORKER_BATCH=1
export NSRES_ROUTER_BIND=127.0.0.1 NSRES_ROUTER_PORT=${NSRES_ROUTER_PORT:-$(free_port)}

dump_logs() {
  echo "----- ${COMPOSE[*]} ps" >&2
  "${COMPOSE[@]}" ps >&2 || true
  echo "----- ${COMPOSE[*]} logs (last 60 lines per container)" >&2
  "${COMPOSE[@]}" logs --no-color --tail=60 >&2 || true
}
finish() {
  local code=$?
  trap - EXIT
  if [ "$code" != 0 ]; then dump_logs; fi
  if [ "$KEEP" = 1 ]; then
    log "COMPOSE_TEST_KEEP=1: leaving the stack up (${COMPOSE[*]} down -v)"
  else
    "${COMPOSE[@]}" down -v --remove-orphans >/dev/null 2>&1 || log "WARNING: compose down failed"
  fi
  if [ "$code" = 0 ]; then log "PASSED in $((SECONDS - T0))s"; fi
  exit "$code"
}
"${COMPOSE[@]}" down -v --remove-orphans >/dev/null 2>&1 || true # leftovers of an aborted run
trap finish EXIT

log "up: router, archive, master, $WORKERS workers (preset $PRESET, run $RUN_ID)"
start=$SECONDS
"${COMPOSE[@]}" up -d --no-build --scale worker="$WORKERS" router archive master worker ||
  die "compose up failed"
log "up took $((SECONDS - start))s"
UP=$SECONDS

cid() { "${COMPOSE[@]}" ps -q "$1"; }
mapfile -t worker_ids < <(cid worker)
((${#worker_ids[@]} == WORKERS)) || die "${#worker_ids[@]} worker containers, want $WORKERS"

# Wait for the master to finish its generations, noting which services report healthy.
# (docker, not docker-compose, in the loop: each docker-compose call costs a second of CPU.)
declare -A seen_healthy=()
all_ids=()
await_master() { # await_master RUN: the master container of RUN runs to exit code 0
  local run=$1 master status code lines now gens=0 up=$SECONDS
  master=$(cid master)
  [ -n "$master" ] || die "no master container for run $run"
  mapfile -t -O "${#all_ids[@]}" all_ids < <("${COMPOSE[@]}" ps -q)
  while :; do
    read -r status code <<<"$("$DOCKER" inspect -f '{{.State.Status}} {{.State.ExitCode}}' "$master")"
    while read -r name health; do
      if [ "$health" = healthy ]; then seen_healthy[$name]=1; fi
    done < <("$DOCKER" inspect -f \
      '{{index .Config.Labels "com.docker.compose.service"}}-{{index .Config.Labels "com.docker.compose.container-number"}} {{if .State.Health}}{{.State.Health.Status}}{{end}}' \
      "${all_ids[@]}" 2>/dev/null || true)
    lines=$("$DOCKER" logs "$master" 2>&1 | grep 'nsres.master INFO gen ' || true)
    now=$(printf '%s' "$lines" | grep -c . || true)
    if ((now > gens)); then
      printf '%s\n' "$lines" | tail -n $((now - gens)) | sed 's/^/  /'
      gens=$now
    fi
    if [ "$status" = exited ]; then
      [ "$code" = 0 ] || die "the master of run $run exited with code $code"
      break
    fi
    ((SECONDS - up < TIMEOUT)) ||
      die "timeout: run $run did not finish within ${TIMEOUT}s (COMPOSE_TEST_TIMEOUT); $gens of $GENERATIONS generations done"
    sleep 2
  done
  log "the master of run $run finished $gens generations in $((SECONDS - up))s"
}
await_master "$RUN_ID"

# Following workers stay when the run ends: none may exit (or restart) before the next run.
sleep 5
running=$("$DOCKER" inspect -f '{{.State.Running}} {{.RestartCount}}' "${worker_ids[@]}" | grep -c '^true 0$' || true)
((running == WORKERS)) || die "$((WORKERS - running)) of $WORKERS following workers left or restarted after run $RUN_ID"
log "all $WORKERS following workers stayed after run $RUN_ID"

log "up: archive and master of run $RUN_ID_2 (the workers are left as they are)"
NSRES_RUN_ID=$RUN_ID_2 "${COMPOSE[@]}" up -d --no-build --no-deps --force-recreate archive master ||
  die "compose up of the second run failed"
await_master "$RUN_ID_2"

# A following worker leaves only on a signal: SIGTERM, within the grace period, exit code 0.
"${COMPOSE[@]}" stop -t 30 worker >/dev/null 2>&1 || die "compose stop worker failed"
log "the $WORKERS workers stopped (SIGTERM)"

# --- 4. checks -----------------------------------------------------------------------------
runs_volume=$("$DOCKER" volume ls -q --filter "label=com.docker.compose.project=$PROJECT" \
  --filter "label=com.docker.compose.volume=runs")
archive_volume=$("$DOCKER" volume ls -q --filter "label=com.docker.compose.project=$PROJECT" \
  --filter "label=com.docker.compose.volume=archive-data")
{ [ -n "$runs_volume" ] && [ -n "$archive_volume" ]; } || die "the runs or archive-data volume is missing"
"$DOCKER" run --rm -v "$runs_volume:/app/runs:ro" -v "$archive_volume:/data:ro" \
  --entrypoint python "$NSRES_IMAGE" -c "
import csv, sys, tomllib
from pathlib import Path
from common.storage.checkpoint import load_checkpoint

gens = $GENERATIONS
def check(run):
    root = Path('/app/runs') / run
    def fail(why):
        sys.exit(f'run folder {root}: {why}')
    for path in (root / 'config.toml', root / 'metrics.csv', root / 'checkpoints' / 'latest.pt'):
        if not path.is_file():
            fail(f'{path.name} is missing')
    config = tomllib.loads((root / 'config.toml').read_text())
    if (config['preset'], config['run']['run_id']) != ('$PRESET', run):
        fail(f'config.toml is for preset {config[\"preset\"]} run {config[\"run\"][\"run_id\"]}')
    rows = list(csv.DictReader(open(root / 'metrics.csv', newline='')))
    if [int(r['generation']) for r in rows] != list(range(gens)):
        fail(f'metrics.csv has generations {[r[\"generation\"] for r in rows]}, want 0..{gens - 1}')
    state, _ = load_checkpoint(root / 'checkpoints' / 'latest.pt')
    if state.generation != gens:
        fail(f'latest.pt is at generation {state.generation}, want {gens}')
    archive = Path('/data') / run / 'archive'
    if not archive.is_dir() or not any(archive.iterdir()):
        sys.exit(f'archive volume: {archive} is empty')
    print(f'run folder {run} ok: config.toml, metrics.csv with {len(rows)} rows, latest.pt at'
          f' generation {state.generation}; archive of {rows[-1][\"archive_size\"]} BCs in {archive}')
    return rows
# One preset and seed: the same results, whichever workers played which task.
timing = {'wall_s', 'dropped_results', 'reassigned_tasks', 'verify_mismatches'}
first, second = ([{k: v for k, v in r.items() if k not in timing} for r in check(run)]
                 for run in ('$RUN_ID', '$RUN_ID_2'))
if first != second:
    sys.exit(f'runs $RUN_ID and $RUN_ID_2 (one preset and seed) differ: {first} != {second}')
print('the two runs have identical metrics, timings aside')
" || die "the run folder check failed"

codes=$("$DOCKER" inspect -f '{{.State.ExitCode}} {{.RestartCount}}' "${worker_ids[@]}" | sort | uniq -c)
[ "$(echo "$codes" | awk '$2 != 0 || $3 != 0' | wc -l)" = 0 ] ||
  die "workers exited with non-zero codes or restarted (count exit restarts): $codes"

# "worker W: run R ended (...) after N episodes; looking for the next run", once per run.
played=$("${COMPOSE[@]}" logs --no-color worker |
  sed -nE 's/.*nsres\.worker INFO worker ([^ ]+): run ([^ ]+) ended \(.*\) after ([0-9]+) episodes.*/\1 \2 \3/p')
for run in "$RUN_ID" "$RUN_ID_2"; do
  printf '%s\n' "$played" | awk -v run="$run" '$2 == run { n = n $3 " "; s += $3 } END {
    printf "compose-test: run %s, episodes per worker: %s(total %d)\n", run, n, s }'
  contributed=$(printf '%s\n' "$played" | awk -v run="$run" '$2 == run && $3 > 0 { print $1 }' | sort -u | wc -l)
  ((contributed == WORKERS)) ||
    die "$contributed distinct workers played episodes in run $run, want $WORKERS"
done
log "each of the $WORKERS following workers played episodes in both runs"

# Containers that exited keep their last probes: count a passed one there too.
while read -r name probes; do
  if [[ " $probes " == *" 0 "* ]]; then seen_healthy[$name]=1; fi
done < <("$DOCKER" inspect -f \
  '{{index .Config.Labels "com.docker.compose.service"}}-{{index .Config.Labels "com.docker.compose.container-number"}} {{if .State.Health}}{{range .State.Health.Log}}{{.ExitCode}} {{end}}{{end}}' \
  $("${COMPOSE[@]}" ps -q))
unhealthy=()
for name in router-1 archive-1 master-1; do
  [ -n "${seen_healthy[$name]:-}" ] || unhealthy+=("$name")
done
((${#unhealthy[@]} == 0)) || die "never saw these healthy: ${unhealthy[*]}"
workers_healthy=$(printf '%s\n' "${!seen_healthy[@]}" | grep -c '^worker-' || true)
((workers_healthy == WORKERS)) || die "only $workers_healthy of $WORKERS workers were ever seen healthy"
log "healthchecks: router, archive, master and all $WORKERS workers seen healthy"
