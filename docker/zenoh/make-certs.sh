#!/usr/bin/env bash
# Make a trial CA and one TLS certificate per role for router-secure.json5 (needs openssl).
#   bash docker/zenoh/make-certs.sh [DIR] [EXTRA_ROUTER_NAME...]
# DIR (default docker/zenoh/certs) gets ca.pem, router.{pem,key} (names: zenoh-router,
# localhost, 127.0.0.1 and the extra names) and {lubtwin-daemon,lubtwin-api,lubtwin-feeder,
# lubtwin-viewer}.{pem,key}: the certificate's common name is the role in the access control.
# For production, issue these from your own PKI; keep ca.key offline.
set -euo pipefail
dir=${1:-"$(dirname "$0")/certs"}
shift || true
mkdir -p "$dir"
cd "$dir"
days=${DAYS:-825}
if [ ! -f ca.pem ]; then
  openssl req -x509 -newkey rsa:3072 -nodes -sha256 -days "$days" \
    -keyout ca.key -out ca.pem -subj "/CN=lubtwin trial CA" >/dev/null 2>&1
fi
issue() {  # name, subjectAltName
  local name=$1 san=$2
  openssl req -newkey rsa:3072 -nodes -sha256 -keyout "$name.key" -out "$name.csr" \
    -subj "/CN=$name" >/dev/null 2>&1
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$name.ext"
  openssl x509 -req -sha256 -days "$days" -in "$name.csr" -CA ca.pem -CAkey ca.key \
    -CAcreateserial -out "$name.pem" -extfile "$name.ext" >/dev/null 2>&1
  rm -f "$name.csr" "$name.ext"
}
san="DNS:zenoh-router,DNS:localhost,IP:127.0.0.1"
for extra in "$@"; do
  case $extra in
    *[!0-9.]*) san="$san,DNS:$extra" ;;
    *) san="$san,IP:$extra" ;;
  esac
done
issue router "$san"
for role in lubtwin-daemon lubtwin-api lubtwin-feeder lubtwin-viewer; do
  issue "$role" "DNS:$role"
done
# zenohd runs as root in its image, the lubtwin containers as uid 10001: give them their keys
chmod 644 ./*.pem
chmod 600 ./*.key ca.key
if [ "$(id -u)" -eq 0 ]; then
  chown 10001 lubtwin-*.key
else
  chmod 644 lubtwin-*.key  # trial only: readable by the containers' user
  echo "note: lubtwin-*.key made world-readable for the containers (run as root to chown them to 10001)"
fi
echo "certificates in $dir: ca.pem, router.pem, lubtwin-{daemon,api,feeder,viewer}.pem (+ .key)"
