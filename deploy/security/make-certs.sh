#!/usr/bin/env bash
# Make everything a secured nsres bus needs, with openssl, into one folder:
#
#   ca.pem, ca-key.pem          a private certificate authority (keep ca-key.pem offline)
#   router.pem, router-key.pem  the router's TLS certificate, signed by the CA
#   users.txt                   the router's user:password dictionary (random passwords)
#   router.json5, master.json5, archive.json5, worker.json5, observer.json5
#                               the configs of this folder with paths and passwords filled in
#
# Usage: deploy/security/make-certs.sh [OUT_DIR] [ROUTER_NAME_OR_IP ...]
#   OUT_DIR defaults to deploy/security/certs.  The router certificate is valid for
#   localhost, router, 127.0.0.1 and ::1 plus every name or IP given; clients must connect
#   to one of them (tls/<name>:7447).  Existing keys and passwords are kept (delete OUT_DIR
#   to start over), so re-running only adds missing files and rewrites the configs.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="${1:-$here/certs}"
shift || true
days="${NSRES_CERT_DAYS:-825}"
roles=(master archive worker observer)

mkdir -p "$out"
out="$(cd "$out" && pwd)"
umask 077

if [[ ! -s "$out/ca.pem" ]]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 \
        -days "$days" -subj "/CN=nsres-ca" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -keyout "$out/ca-key.pem" -out "$out/ca.pem" 2>/dev/null
fi

if [[ ! -s "$out/router.pem" ]]; then
    san="DNS:localhost,DNS:router,IP:127.0.0.1,IP:::1"
    for name in "$@"; do
        if [[ "$name" =~ ^[0-9.]+$ || "$name" == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
    done
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 \
        -subj "/CN=nsres-router" -keyout "$out/router-key.pem" -out "$out/router.csr" 2>/dev/null
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" \
        "extendedKeyUsage=serverAuth" "subjectAltName=$san" > "$out/router.ext"
    openssl x509 -req -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -CAcreateserial -days "$days" -sha256 -extfile "$out/router.ext" \
        -out "$out/router.pem" 2>/dev/null
    rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
fi

touch "$out/users.txt"
for role in "${roles[@]}"; do
    if ! grep -q "^$role:" "$out/users.txt"; then
        echo "$role:$(openssl rand -hex 16)" >> "$out/users.txt"
    fi
done

# The configs name their files under deploy/security/certs/ and carry CHANGE-ME passwords:
# point them at $out and fill in each role's password.
for name in router "${roles[@]}"; do
    password="$(grep "^$name:" "$out/users.txt" | cut -d: -f2- || true)"
    sed -e "s|deploy/security/certs/|$out/|g" -e "s|CHANGE-ME|$password|g" \
        "$here/$name.json5" > "$out/$name.json5"
done
chmod 644 "$out/ca.pem" "$out/router.pem"

echo "wrote CA, router certificate, users.txt and configs to $out"
openssl x509 -in "$out/router.pem" -noout -ext subjectAltName 2>/dev/null | tail -n +2 | sed 's/^ */router certificate names: /'
