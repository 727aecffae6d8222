#!/usr/bin/env bash
# Build a local stand-in for the official `python:3.11-slim` image.
#
# Why: Docker Hub is not reachable from the dev/CI machines, but the Debian
# mirror is. So we debootstrap a minimal bookworm rootfs with Debian's
# python3 (3.11), put a venv at /usr/local so `python`, `python3` and `pip`
# live in /usr/local/bin exactly like the official image, and `docker import`
# it under the official tag. Our Dockerfiles then build unchanged.
#
# Idempotent: does nothing if the tag already exists; reuses the cached
# rootfs tarball (and downloaded .debs) under $BUILD_DIR when present.
#
# Env knobs:
#   BUILD_DIR   cache dir (default: <repo>/deploy/build/base-image, git-ignored)
#   MIRROR      Debian mirror (default: the one the host's apt sources use)
#   SEC_MIRROR  Debian security mirror (default: from host apt sources)
#   IMAGE_TAG   tag to import as (default: python:3.11-slim)
#   FORCE=1     rebuild and re-import even if the tag/tarball exist
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
BUILD_DIR=${BUILD_DIR:-$REPO/deploy/build/base-image}
IMAGE_TAG=${IMAGE_TAG:-python:3.11-slim}
SUITE=bookworm
FORCE=${FORCE:-0}
# Debian's client, not a newer static CLI that may shadow it in /usr/local/bin.
DOCKER=/usr/bin/docker
[ -x "$DOCKER" ] || DOCKER=docker

# Packages on top of minbase. passwd gives useradd (minbase has it today,
# but our Dockerfiles rely on it, so say so).
INCLUDE=python3,python3-venv,python3-pip,ca-certificates,passwd

# Bump when the recipe below changes, so cached tarballs are not reused.
RECIPE_VERSION=1

log() { echo "make-base-image: $*"; }

if [ "$FORCE" != 1 ] && "$DOCKER" image inspect "$IMAGE_TAG" >/dev/null 2>&1; then
  log "$IMAGE_TAG already present; nothing to do"
  exit 0
fi

# --- Find the Debian mirror the host already uses (it is reachable). -------
# Reads one-line *.list files and deb822 *.sources files, like apt does;
# files with other suffixes (e.g. *.disabled) are ignored, as apt ignores them.
find_uri() { # $1 = suite to look for, e.g. bookworm or bookworm-security
  local suite=$1 f
  shopt -s nullglob
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    # deb [opts] URI SUITE COMPONENTS...
    awk -v s="$suite" '
      $1 == "deb" { i = 2; if ($2 ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
                    if ($(i+1) == s) { print $i; exit } }' "$f"
  done
  for f in /etc/apt/sources.list.d/*.sources; do
    # deb822 paragraphs; want Types: deb and the suite in Suites:
    awk -v s="$suite" -v RS= '
      { types = uris = suites = ""; enabled = 1
        n = split($0, L, "\n")
        for (k = 1; k <= n; k++) {
          if (L[k] ~ /^Types:/)   types  = " " substr(L[k], 7)  " "
          if (L[k] ~ /^URIs:/)    uris   = substr(L[k], 6)
          if (L[k] ~ /^Suites:/)  suites = " " substr(L[k], 8) " "
          if (L[k] ~ /^Enabled:[[:space:]]*no/) enabled = 0
        }
        gsub(/[[:space:]]+/, " ", suites); gsub(/[[:space:]]+/, " ", types)
        if (enabled && types ~ / deb / && suites ~ (" " s " ")) {
          split(uris, U, " "); for (u in U) if (U[u] != "") { print U[u]; exit }
        }
      }' "$f"
  done
}
MIRROR=${MIRROR:-$(find_uri "$SUITE" | head -n1)}
SEC_MIRROR=${SEC_MIRROR:-$(find_uri "$SUITE-security" | head -n1)}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
SEC_MIRROR=${SEC_MIRROR:-${MIRROR%/debian}/debian-security}
log "mirror: $MIRROR  security: $SEC_MIRROR"

# Extra CA certs the host trusts (e.g. a TLS-intercepting egress proxy in front
# of PyPI). Without them `pip install` in a container fails with
# CERTIFICATE_VERIFY_FAILED. These are public certs, not secrets.
shopt -s nullglob
HOST_CAS=(/usr/local/share/ca-certificates/*.crt)
shopt -u nullglob

# Cache key: anything that changes the rootfs content.
KEY=$( {
  printf '%s\n' "$RECIPE_VERSION" "$SUITE" "$INCLUDE" "$MIRROR" "$SEC_MIRROR"
  ((${#HOST_CAS[@]} == 0)) || cat "${HOST_CAS[@]}"
} | sha256sum | cut -c1-12)
TARBALL=$BUILD_DIR/rootfs-$SUITE-py311-$KEY.tar.gz
DEB_CACHE=$BUILD_DIR/debs # debootstrap --cache-dir: keeps downloaded .debs
mkdir -p "$BUILD_DIR" "$DEB_CACHE"

if [ "$FORCE" = 1 ] || [ ! -s "$TARBALL" ]; then
  command -v debootstrap >/dev/null || {
    echo "make-base-image: ERROR debootstrap missing (run setup-engine.sh)" >&2
    exit 1
  }
  ROOT=$(mktemp -d "$BUILD_DIR/rootfs.XXXXXX")
  # Always clean the scratch rootfs, and never leave /proc etc. mounted in it.
  cleanup() {
    local m
    for m in proc sys dev/pts dev; do
      if mountpoint -q "$ROOT/$m" 2>/dev/null; then umount -l "$ROOT/$m" || true; fi
    done
    rm -rf --one-file-system "$ROOT"
  }
  trap cleanup EXIT

  log "debootstrap $SUITE (minbase) into $ROOT"
  start=$SECONDS
  debootstrap --variant=minbase --include="$INCLUDE" --cache-dir="$DEB_CACHE" \
    "$SUITE" "$ROOT" "$MIRROR"
  log "debootstrap took $((SECONDS - start))s"

  # apt inside containers must use the same reachable mirror.
  cat >"$ROOT/etc/apt/sources.list" <<EOS
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb $SEC_MIRROR $SUITE-security main
EOS

  if ((${#HOST_CAS[@]})); then
    log "adding host CA certs: ${HOST_CAS[*]##*/}"
    cp "${HOST_CAS[@]}" "$ROOT/usr/local/share/ca-certificates/"
    chroot "$ROOT" update-ca-certificates >/dev/null
  fi

  # The official image keeps its interpreter in /usr/local/bin. A venv at
  # /usr/local gives the same layout, and a pip that installs packages as root
  # without tripping Debian's PEP 668 "externally-managed" guard.
  chroot "$ROOT" /usr/bin/python3 -m venv /usr/local
  [ -e "$ROOT/usr/local/bin/python" ] || ln -s python3 "$ROOT/usr/local/bin/python"
  [ -e "$ROOT/usr/local/bin/pip" ] || ln -s pip3 "$ROOT/usr/local/bin/pip"
  # Quieter builds: no "new pip available" nag on every RUN pip install.
  cat >"$ROOT/etc/pip.conf" <<'EOS'
[global]
disable-pip-version-check = true
EOS

  # Slim it down: apt lists and caches, docs, man pages, host leftovers.
  rm -rf "$ROOT"/var/lib/apt/lists/* "$ROOT"/var/cache/apt/*.bin \
    "$ROOT"/var/cache/apt/archives/*.deb "$ROOT"/usr/share/doc/* \
    "$ROOT"/usr/share/man/* "$ROOT"/usr/share/info/* "$ROOT"/var/log/*.log \
    "$ROOT"/tmp/* "$ROOT"/root/.cache
  find "$ROOT/usr" -name __pycache__ -type d -prune -exec rm -rf {} +
  # Docker bind-mounts its own resolv.conf/hosts/hostname; do not bake the host's.
  : >"$ROOT/etc/resolv.conf"
  : >"$ROOT/etc/hostname"

  log "packing $TARBALL"
  tar --numeric-owner --xattrs -C "$ROOT" -czf "$TARBALL.tmp" .
  mv "$TARBALL.tmp" "$TARBALL"
  # Drop tarballs of older recipes so the cache does not grow without bound.
  find "$BUILD_DIR" -maxdepth 1 -name 'rootfs-*.tar.gz' ! -path "$TARBALL" -delete
  cleanup
  trap - EXIT
else
  log "reusing cached $TARBALL"
fi

log "docker import as $IMAGE_TAG"
OLD_ID=$("$DOCKER" image inspect -f '{{.Id}}' "$IMAGE_TAG" 2>/dev/null || true)
"$DOCKER" import \
  --change 'ENV PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'ENV SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt' \
  --change 'ENV REQUESTS_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt' \
  --change 'LABEL org.opencontainers.image.description=local-debootstrap-python-3.11-slim' \
  --change 'CMD ["python3"]' \
  "$TARBALL" "$IMAGE_TAG" >/dev/null
# A FORCE rebuild leaves the previous import untagged; drop it unless in use.
if [ -n "$OLD_ID" ]; then "$DOCKER" rmi "$OLD_ID" >/dev/null 2>&1 || true; fi
"$DOCKER" run --rm "$IMAGE_TAG" python -c 'import sys, ssl; print("base image ok:", sys.version.split()[0], sys.prefix)'
"$DOCKER" image ls "$IMAGE_TAG"
