#!/usr/bin/env bash
# Make a private CA, one certificate per identity, and the rendered Zenoh configs of the secure
# profile, into OUT_DIR. Nothing here is committed: run it on each deployment (or in a test).
#
#   deploy/zenoh-secure/make-certs.sh OUT_DIR [ROUTER_HOST ...]
#
# Identities are certificate common names: the router ACL lets only "pilot" and "operator" put
# on mav/*/cmd. ROUTER_HOST names (default: localhost 127.0.0.1 router) go in the router's
# certificate so clients can verify it by the name they connect to.
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR [ROUTER_HOST ...]}
shift || true
hosts=("$@")
[ ${#hosts[@]} -eq 0 ] && hosts=(localhost 127.0.0.1 router)
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out"
cd "$out"
days=825

openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
  -subj "/CN=mavnav-ca" -keyout ca-key.pem -out ca.pem 2>/dev/null

san=""
for h in "${hosts[@]}"; do
  if [[ $h =~ ^[0-9.]+$ ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
san=${san%,}

issue() {  # issue NAME CN [SAN]
  local name=$1 cn=$2 ext=${3:-}
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$cn" \
    -keyout "$name-key.pem" -out "$name.csr" 2>/dev/null
  local extfile
  extfile=$(mktemp)
  {
    echo "basicConstraints=CA:FALSE"
    echo "keyUsage=digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=serverAuth,clientAuth"
    if [ -n "$ext" ]; then echo "subjectAltName=$ext"; else echo "subjectAltName=DNS:$cn"; fi
  } >"$extfile"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days "$days" \
    -extfile "$extfile" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$extfile"
}

issue router router "$san"
for role in edge sim gcs pilot operator trainer; do
  issue "$role" "$role"
  sed -e "s#@CERTS@#$PWD#g" -e "s#@ROLE@#$role#g" "$here/client.json5" >"$role.json5"
done
sed -e "s#@CERTS@#$PWD#g" "$here/router.json5" >router.json5
chmod 600 ./*-key.pem
echo "certificates and configs in $PWD"
