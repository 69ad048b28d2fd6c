#!/usr/bin/env bash
# A throwaway certificate authority and one certificate per role, for TLS with mutual authentication in tests and
# trials (never for production: the CA key sits beside the certificates, unprotected).
#
#   deploy/make_test_ca.sh DIR [ROLE ...]       # default roles: router replay learner actor status
#
# Writes DIR/ca.pem (and ca-key.pem), and for each ROLE DIR/ROLE.pem + DIR/ROLE-key.pem: an EC P-256 key and a
# certificate signed by the CA whose common name is the role (what Zenoh's access control matches with
# `cert_common_names`), valid for server and client authentication, with subjectAltName localhost and 127.0.0.1 (so a
# `tls/localhost:PORT` or `tls/127.0.0.1:PORT` endpoint verifies). Keys are readable by their owner only.
set -euo pipefail
if [[ $# -lt 1 ]]; then
  echo "usage: $0 DIR [ROLE ...]" >&2
  exit 2
fi
dir=$1
shift
roles=("$@")
[[ ${#roles[@]} -gt 0 ]] || roles=(router replay learner actor status)
san=${COOP_TLS_SAN:-DNS:localhost,IP:127.0.0.1}
mkdir -p "$dir"
umask 077
cd "$dir"
if [[ ! -f ca.pem ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 30 -subj "/CN=coop-rl test CA" \
    -keyout ca-key.pem -out ca.pem \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi
for role in "${roles[@]}"; do
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$role" \
    -keyout "$role-key.pem" -out "$role.csr" 2>/dev/null
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' \
    "$san" >"$role.ext"
  openssl x509 -req -in "$role.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 30 -sha256 \
    -extfile "$role.ext" -out "$role.pem" 2>/dev/null
  rm -f "$role.csr" "$role.ext"
  chmod 644 "$role.pem"
done
chmod 644 ca.pem
echo "$dir: ca.pem and ${roles[*]}"
