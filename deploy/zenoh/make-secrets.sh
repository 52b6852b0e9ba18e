#!/bin/sh
# Generate the secrets the Zenoh configurations in this folder refer to.
#
#   deploy/zenoh/make-secrets.sh [OUT_DIR]        (default: deploy/zenoh/secrets)
#
# Writes, with the openssl CLI only:
#   ca.pem, ca-key.pem               a private certificate authority (EC P-256, 10 years)
#   <role>.pem, <role>-key.pem       for role in router plant controller observer:
#                                    certificate CN=<role> signed by the CA (1 year)
#   users.txt                        the plant's user:password dictionary (controller, observer)
#   controller.cred, observer.cred   one "user:password" line each, for the connecting side
#
# The Zenoh access-control subjects match the certificate common names and the
# user names, so the role names above are part of the security configuration.
# Each certificate carries SANs DNS:<role>, DNS:localhost, IP:127.0.0.1 plus
# whatever $ZENOH_SAN holds (e.g. ZENOH_SAN="IP:10.0.0.5,DNS:router.lan" for a
# router reached across machines), and both TLS usages, so any role can be the
# listening or the connecting side. An existing CA in OUT_DIR is reused (new
# certificates, same trust); delete OUT_DIR to start a new trust domain.
# Private keys and passwords are created mode 0600, and OUT_DIR holds a
# .gitignore of '*' so that git leaves it out.
set -eu

out=${1:-$(dirname "$0")/secrets}
mkdir -p "$out"
umask 077
cd "$out"
# The folder ignores itself, so that no secret is committed by mistake.
printf '*\n' >.gitignore

if [ ! -f ca.pem ] || [ ! -f ca-key.pem ]; then
    openssl ecparam -name prime256v1 -genkey -noout -out ca-key.pem
    openssl req -x509 -new -key ca-key.pem -sha256 -days 3650 -out ca.pem \
        -subj "/O=amsitl/CN=amsitl zenoh CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign"
fi

for role in router plant controller observer; do
    san="DNS:$role,DNS:localhost,IP:127.0.0.1${ZENOH_SAN:+,$ZENOH_SAN}"
    openssl ecparam -name prime256v1 -genkey -noout -out "$role-key.pem"
    openssl req -new -key "$role-key.pem" -subj "/O=amsitl/CN=$role" -out "$role.csr"
    printf '%s\n' \
        "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=$san" >"$role.ext"
    openssl x509 -req -in "$role.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -sha256 -days 365 -extfile "$role.ext" -out "$role.pem" 2>/dev/null
    rm -f "$role.csr" "$role.ext"
done
rm -f ca.srl

# Passwords: 128 random bits in hex, so no character the dictionary format
# ("user:password" per line) or a JSON string would need to escape.
: >users.txt
for user in controller observer; do
    password=$(openssl rand -hex 16)
    printf '%s:%s\n' "$user" "$password" >>users.txt
    printf '%s:%s\n' "$user" "$password" >"$user.cred"
done
chmod 644 ca.pem router.pem plant.pem controller.pem observer.pem
echo "secrets written to $out"
