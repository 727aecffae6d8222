#!/usr/bin/env bash
# Install and start a local Docker engine (Debian packages) for the
# docker-compose integration tests. Idempotent: safe to rerun.
#
# Why not systemd: the dev/CI machines run without an init system, so dockerd
# is started by hand in the background and logs to a file under /tmp.
set -euo pipefail

LOG=${DOCKERD_LOG:-/tmp/dockerd.log}
WAIT_SECS=${DOCKERD_WAIT_SECS:-60}
# Use Debian's client explicitly: a newer static docker CLI may shadow it in
# /usr/local/bin, and it talks to the 20.10 daemon only via API negotiation.
DOCKER=/usr/bin/docker

need_pkgs=()
for p in docker.io docker-compose debootstrap; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' \
    || need_pkgs+=("$p")
done
if ((${#need_pkgs[@]})); then
  echo "setup-engine: installing ${need_pkgs[*]}"
  # update first: a fresh machine may have no (or stale) package lists
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    "${need_pkgs[@]}" >/dev/null
fi

if "$DOCKER" info >/dev/null 2>&1; then
  echo "setup-engine: dockerd already answering"
  exit 0
fi

start_dockerd() {
  echo "setup-engine: starting dockerd (log: $LOG)"
  # A SIGKILLed dockerd (e.g. a session that was stopped) leaves its pid file;
  # if that pid gets reused, dockerd refuses to start. Nothing runs, so drop it.
  rm -f /var/run/docker.pid
  echo "=== $(date -u +%FT%TZ) setup-engine: starting dockerd" >>"$LOG"
  # setsid+nohup: keep dockerd alive after this shell (and its job group) exits.
  # overlay2 works on the ext4 root here; fail loudly if it ever does not.
  setsid nohup dockerd --storage-driver=overlay2 >>"$LOG" 2>&1 </dev/null &
  DOCKERD_PID=$!
  STARTED_BY_US=1
}

STARTED_BY_US=0
DOCKERD_PID=$(pgrep -x dockerd | head -n1 || true)
if [ -z "$DOCKERD_PID" ]; then
  start_dockerd
else
  echo "setup-engine: dockerd (pid $DOCKERD_PID) running but not answering yet; waiting"
fi

# Bounded wait: dockerd also has to start its own containerd first.
for ((i = 0; i < WAIT_SECS; i++)); do
  if "$DOCKER" info >/dev/null 2>&1; then
    echo "setup-engine: dockerd ready after ${i}s"
    exit 0
  fi
  # Check the pid, not the name: right after the fork the child is not yet
  # called "dockerd", and a name check would report a false exit.
  if ! kill -0 "$DOCKERD_PID" 2>/dev/null; then
    if [ "$STARTED_BY_US" = 0 ]; then
      # The dockerd we found was a dying one (e.g. just killed): start ours.
      start_dockerd
    else
      echo "setup-engine: ERROR dockerd exited; last log lines:" >&2
      tail -n 30 "$LOG" >&2 || true
      exit 1
    fi
  fi
  sleep 1
done
echo "setup-engine: ERROR dockerd did not answer within ${WAIT_SECS}s; last log lines:" >&2
tail -n 30 "$LOG" >&2 || true
exit 1
