#!/usr/bin/env bash
# Make a private certificate authority and the certificates of an rbpose deployment with the openssl CLI.
#
#   examples/secure/make_certs.sh OUT_DIR [NAME ...]
#
# Writes OUT_DIR/ca.pem (+ ca.key, keep it offline), OUT_DIR/router.{pem,key} (a server certificate valid for
# the names in $ROUTER_HOSTS, default "localhost 127.0.0.1"), and OUT_DIR/NAME.{pem,key} for each NAME
# (default: camera gpu filter client consumer monitor): client certificates whose common name is NAME, the
# name the router's access control matches. Keys are EC P-256; certificates are valid $DAYS days (default 365).
# An existing CA in OUT_DIR is reused, so more service certificates can be added later.
set -euo pipefail
out=${1:?usage: make_certs.sh OUT_DIR [NAME ...]}
shift
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(camera gpu filter client consumer monitor)
days=${DAYS:-365}
hosts=${ROUTER_HOSTS:-localhost 127.0.0.1}
mkdir -p "$out"
cd "$out"
umask 077

if [ ! -f ca.pem ]; then
  openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout ca.key -out ca.pem \
    -days "$days" -subj "/CN=rbpose-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

# sign NAME EXT_FILE: NAME.key + NAME.pem signed by the CA.
sign() {
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$1.key" -out "$1.csr" \
    -subj "/CN=$1" 2>/dev/null
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$1.pem" -days "$days" \
    -extfile "$2" 2>/dev/null
  rm -f "$1.csr"
}

san=""
for h in $hosts; do
  if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' \
  "${san%,}" > router.ext
sign router router.ext

printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n' > client.ext
for n in "${names[@]}"; do
  [[ $n =~ ^[A-Za-z0-9_.-]{1,64}$ ]] || { echo "bad certificate name: $n" >&2; exit 2; }
  sign "$n" client.ext
done
rm -f router.ext client.ext
chmod 644 ./*.pem
echo "certificates in $PWD: ca.pem router.pem ${names[*]/%/.pem}"
