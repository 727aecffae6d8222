#!/usr/bin/env bash
# Make everything a secured nsres bus needs, with openssl, into one folder:
#
#   ca.pem, ca-key.pem          a private certificate authority (keep ca-key.pem offline)
#   router.pem, router-key.pem  the router's TLS certificate, signed by the CA
#   users.txt                   the router's user:password dictionary (random passwords)
#   router.json5, master.json5, archive.json5, observer.json5, worker-1.json5 ... worker-N.json5
#                               the configs of this folder with paths and passwords filled in;
#                               each worker has its own login (worker-<i>), and the router's ACL
#                               binds it to its own result, claim and liveliness keys
#
# Usage: [NSRES_WORKER_LOGINS=N] deploy/security/make-certs.sh [OUT_DIR] [ROUTER_NAME_OR_IP ...]
#   OUT_DIR defaults to deploy/security/certs.  The router certificate is valid for
#   localhost, router, 127.0.0.1 and ::1 plus every name or IP given; clients must connect
#   to one of them (tls/<name>:7447).  N worker logins (default 16) are made.  Existing keys
#   and passwords are kept (delete OUT_DIR to start over), so re-running only adds missing
#   files and logins and rewrites the configs.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="${1:-$here/certs}"
shift || true
days="${NSRES_CERT_DAYS:-825}"
logins="${NSRES_WORKER_LOGINS:-16}"
[[ "$logins" =~ ^[1-9][0-9]{0,3}$ ]] || { echo "NSRES_WORKER_LOGINS: expected 1..9999, got '$logins'" >&2; exit 2; }
roles=(master archive observer)
workers=()
for ((i = 1; i <= logins; i++)); do workers+=("worker-$i"); done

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
for user in "${roles[@]}" "${workers[@]}"; do
    if ! grep -q "^$user:" "$out/users.txt"; then
        echo "$user:$(openssl rand -hex 16)" >> "$out/users.txt"
    fi
done

# The router's ACL: one rule, subject and policy per worker login, where the template's
# "// @WORKER-...@" lines stand.
rules="" names="" subjects="" policies=""
for user in "${workers[@]}"; do
    rules+="      { id: \"$user-own\", permission: \"allow\", flows: [\"ingress\"],
        messages: [\"put\", \"query\", \"liveliness_token\"],
        key_exprs: [\"nsres/*/result/$user\", \"nsres/*/claim/$user\",
                    \"nsres/*/alive/worker/$user\"] },
"
    names+="        \"$user\",
"
    subjects+="      { id: \"$user\", usernames: [\"$user\"] },
"
    policies+="      { id: \"$user\", subjects: [\"$user\"], rules: [\"$user-own\"] },
"
done
RULES="$rules" NAMES="$names" SUBJECTS="$subjects" POLICIES="$policies" awk '
    /\/\/ @WORKER-RULES@/ { printf "%s", ENVIRON["RULES"]; next }
    /\/\/ @WORKER-NAMES@/ { printf "%s", ENVIRON["NAMES"]; next }
    /\/\/ @WORKER-SUBJECTS@/ { printf "%s", ENVIRON["SUBJECTS"]; next }
    /\/\/ @WORKER-POLICIES@/ { printf "%s", ENVIRON["POLICIES"]; next }
    { print }
' "$here/router.json5" | sed -e "s|deploy/security/certs/|$out/|g" > "$out/router.json5"

# The client configs name their files under deploy/security/certs/ and carry CHANGE-ME
# passwords (and the worker template a WORKER-ID user): point them at $out, fill them in.
password_of() { grep "^$1:" "$out/users.txt" | cut -d: -f2- || true; }
for name in "${roles[@]}"; do
    sed -e "s|deploy/security/certs/|$out/|g" -e "s|CHANGE-ME|$(password_of "$name")|g" \
        "$here/$name.json5" > "$out/$name.json5"
done
for user in "${workers[@]}"; do
    sed -e "s|deploy/security/certs/|$out/|g" -e "s|CHANGE-ME|$(password_of "$user")|g" \
        -e "s|\"WORKER-ID\"|\"$user\"|g" "$here/worker.json5" > "$out/$user.json5"
done
rm -f "$out/worker.json5"  # the shared worker login of older versions is gone
chmod 644 "$out/ca.pem" "$out/router.pem"

echo "wrote CA, router certificate, users.txt and configs (workers: worker-1 ... worker-$logins) to $out"
openssl x509 -in "$out/router.pem" -noout -ext subjectAltName 2>/dev/null | tail -n +2 | sed 's/^ */router certificate names: /'
