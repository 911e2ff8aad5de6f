#!/bin/sh
# Makes a private CA and the certificates of a slearn deployment with openssl.
#
#     deploy/zenoh/tls/make-certs.sh OUT_DIR [ROUTER_NAME...]
#
# OUT_DIR gets
#   ca.pem, ca-key.pem        the CA (keep ca-key.pem offline; only ca.pem is deployed)
#   router.pem, router-key.pem   the router's server certificate, CN "router", valid for the
#                                DNS names and IP addresses given as ROUTER_NAME (default:
#                                router localhost 127.0.0.1 ::1); server use only, so it
#                                cannot log in to another router as a client
#   router-link.pem, -key.pem    what a router shows when it connects to another router
#                                (mTLS router networks), CN "router-link"; client use only
#   <name>.pem, <name>-key.pem   one client certificate per name of $SLEARN_CERT_NAMES
#                                (default: engine-main planner-p0 client operator
#                                world-w0..world-w7); its CN is the name, which the mTLS ACL
#                                uses as identity; client use only
#
# Keys are ECDSA P-256 (PKCS#8), certificates valid for $SLEARN_CERT_DAYS days (default
# 365). Nothing here is committed: certificates are made per deployment (and per test).
set -eu

out=${1:?usage: make-certs.sh OUT_DIR [ROUTER_NAME...]}
shift
[ "$#" -gt 0 ] || set -- router localhost 127.0.0.1 ::1
days=${SLEARN_CERT_DAYS:-365}
names=${SLEARN_CERT_NAMES:-"engine-main planner-p0 client operator world-w0 world-w1 world-w2 world-w3 world-w4 world-w5 world-w6 world-w7"}

mkdir -p "$out"
cd "$out"
umask 077

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# sign NAME USE SAN: a certificate for NAME (CN) signed by the CA, for USE (serverAuth: the
# listening side of a link; clientAuth: the connecting side). One use per certificate, so a
# router's server key never doubles as a client identity.
sign() {
    key "$1-key.pem"
    openssl req -new -key "$1-key.pem" -subj "/CN=$1" -out "$1.csr" 2>/dev/null
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature,keyEncipherment"
        echo "extendedKeyUsage=$2"
        echo "subjectAltName=$3"
    } > "$1.ext"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days "$days" \
        -sha256 -extfile "$1.ext" -out "$1.pem" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
}

if [ ! -f ca.pem ]; then
    key ca-key.pem
    openssl req -new -x509 -key ca-key.pem -subj "/CN=slearn CA" -days "$days" -sha256 \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.pem 2>/dev/null
fi

san=""
for n in "$@"; do
    case "$n" in
        *:*|[0-9]*.[0-9]*.[0-9]*.[0-9]*) san="$san,IP:$n" ;;
        *) san="$san,DNS:$n" ;;
    esac
done
sign router serverAuth "${san#,}"
sign router-link clientAuth "DNS:router-link"

for n in $names; do
    sign "$n" clientAuth "DNS:$n"
done
rm -f ca.srl
chmod 644 ./*.pem
chmod 600 ./*-key.pem
echo "certificates in $(pwd): ca.pem router.pem router-link.pem $(echo "$names" | sed 's/\([^ ]*\)/\1.pem/g')"
