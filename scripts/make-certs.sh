#!/usr/bin/env bash
# Make leafbot's secrets for a secured deployment (mutual TLS + user/password + access control):
#
#   OUT/ca.pem, ca-key.pem            the leafbot CA (kept if it already exists)
#   OUT/robot.pem, robot-key.pem      the robot router's certificate (CN=robot, serverAuth+clientAuth)
#   OUT/laptop.pem, laptop-key.pem    the laptop's client certificate (CN=laptop, clientAuth)
#   OUT/users.txt                     the router's user:password dictionary, one user per service
#                                     (kept if it exists, so running this again keeps the passwords)
#   OUT/zenoh/<user>.json5            one Zenoh client config per user: its credentials, and for
#                                     the laptop's users the TLS client certificate
#
# Usage: scripts/make-certs.sh [-o OUT] [-n ROBOT_NAMES] [-d DAYS]
#   -o OUT          output folder (default: secrets/ at the repository root)
#   -n ROBOT_NAMES  comma-separated DNS names / IP addresses of the robot, put in its
#                   certificate's subjectAltName (default: robot.local,localhost,127.0.0.1);
#                   the laptop must connect with one of them
#   -d DAYS         validity of the certificates (default 825)
#
# The secure router config (config/zenoh/robot-router-secure.json5) expects these files in
# /etc/leafbot/secrets/; docker-compose mounts OUT there (see docs/deploy.md). Copy OUT to the
# robot and the laptop over a channel you trust; the laptop does not need ca-key.pem.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="$here/secrets"
names="robot.local,localhost,127.0.0.1"
days=825
while getopts "o:n:d:h" opt; do
  case "$opt" in
    o) out="$OPTARG" ;;
    n) names="$OPTARG" ;;
    d) days="$OPTARG" ;;
    h) sed -n '2,24p' "$0"; exit 0 ;;
    *) echo "usage: $0 [-o OUT] [-n ROBOT_NAMES] [-d DAYS]" >&2; exit 2 ;;
  esac
done
command -v openssl >/dev/null || { echo "make-certs: openssl is not installed (apt-get install openssl)" >&2; exit 1; }

ROBOT_USERS=(camera arm cutter)
LAPTOP_USERS=(perception orchestrator recorder operator)
SIM_USERS=(world)

umask 077
mkdir -p "$out/zenoh"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

san=""
IFS=',' read -r -a name_list <<<"$names"
for n in "${name_list[@]}"; do
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san="${san%,}"

if [[ ! -f "$out/ca.pem" || ! -f "$out/ca-key.pem" ]]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca-key.pem"
  openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days "$days" \
    -subj "/O=leafbot/CN=leafbot CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"
  echo "make-certs: new CA in $out/ca.pem"
else
  echo "make-certs: keeping the CA in $out/ca.pem"
fi

# issue NAME CN EXTENDED_KEY_USAGE SUBJECT_ALT_NAME
issue() {
  local name="$1" cn="$2" eku="$3" alt="$4"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$name-key.pem"
  openssl req -new -key "$out/$name-key.pem" -subj "/O=leafbot/CN=$cn" -out "$tmp/$name.csr"
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=$eku"
    echo "subjectAltName=$alt"
  } >"$tmp/$name.ext"
  openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
    -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -sha256 \
    -extfile "$tmp/$name.ext" -out "$out/$name.pem" 2>/dev/null
  openssl verify -CAfile "$out/ca.pem" "$out/$name.pem" >/dev/null
  echo "make-certs: $out/$name.pem (CN=$cn, $alt)"
}
issue robot robot "serverAuth,clientAuth" "$san"
issue laptop laptop "clientAuth" "DNS:laptop"

if [[ ! -f "$out/users.txt" ]]; then
  for u in "${ROBOT_USERS[@]}" "${LAPTOP_USERS[@]}" "${SIM_USERS[@]}"; do
    echo "$u:$(openssl rand -hex 16)"
  done >"$out/users.txt"
  echo "make-certs: new passwords in $out/users.txt"
fi

password_of() { awk -F: -v u="$1" '$1 == u { print $2 }' "$out/users.txt"; }

# client_config USER CONNECT_ENDPOINT [tls]
client_config() {
  local user="$1" endpoint="$2" tls="${3:-}" pw
  pw="$(password_of "$user")"
  [[ -n "$pw" ]] || { echo "make-certs: no password for $user in $out/users.txt" >&2; exit 1; }
  {
    echo "// leafbot's Zenoh client config for the user '$user' (made by scripts/make-certs.sh)."
    echo "{"
    echo "  mode: \"client\","
    echo "  connect: { endpoints: [\"$endpoint\"], timeout_ms: -1 },"
    echo "  scouting: { multicast: { enabled: false } },"
    echo "  transport: {"
    echo "    auth: { usrpwd: { user: \"$user\", password: \"$pw\" } },"
    if [[ -n "$tls" ]]; then
      echo "    link: {"
      echo "      tx: { lease: 3000, keep_alive: 4 },"
      echo "      tls: {"
      echo "        root_ca_certificate: \"/etc/leafbot/secrets/ca.pem\","
      echo "        connect_certificate: \"/etc/leafbot/secrets/laptop.pem\","
      echo "        connect_private_key: \"/etc/leafbot/secrets/laptop-key.pem\","
      echo "        enable_mtls: true,"
      echo "      },"
      echo "    },"
    fi
    echo "  },"
    echo "}"
  } >"$out/zenoh/$user.json5"
}
for u in "${ROBOT_USERS[@]}" "${SIM_USERS[@]}"; do client_config "$u" "tcp/127.0.0.1:7447"; done
for u in "${LAPTOP_USERS[@]}"; do client_config "$u" "tls/${name_list[0]}:7443" tls; done
chmod 0644 "$out/ca.pem" "$out/robot.pem" "$out/laptop.pem"
echo "make-certs: client configs in $out/zenoh/ (the laptop's connect to tls/${name_list[0]}:7443)"
