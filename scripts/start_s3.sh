#!/usr/bin/env bash
# Starts a throwaway S3-compatible server on loopback (moto's server mode, from PyPI, in a
# virtualenv) with one bucket, for the blob store tests and benches. Prints the variables
# that point the server and the tests at it, as `export` lines for `eval`:
#
#   eval "$(scripts/start_s3.sh)"
#
#   S3PORT     port to listen on (default 55500)
#   S3BUCKET   bucket to create (default commonfate-test)
#   S3VENV     virtualenv for moto (default /tmp/commonfate-moto)
#
# Stop it with: kill "$(cat "$S3VENV/server-$S3PORT.pid")".
set -euo pipefail
port="${S3PORT:-55500}"
bucket="${S3BUCKET:-commonfate-test}"
venv="${S3VENV:-/tmp/commonfate-moto}"
if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
  echo "port $port on 127.0.0.1 is in use (a server left by an earlier run?): stop it, or set S3PORT" >&2
  exit 1
fi

if [ ! -x "$venv/bin/moto_server" ]; then
  echo "installing moto[server] from PyPI into $venv" >&2
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install -q "moto[server]==5.2.7" >&2
fi
log="$venv/server-$port.log"
nohup "$venv/bin/moto_server" -H 127.0.0.1 -p "$port" >"$log" 2>&1 &
echo $! >"$venv/server-$port.pid"
for _ in $(seq 1 100); do
  if curl -s -o /dev/null "http://127.0.0.1:$port/"; then break; fi
  sleep 0.1
done
# moto accepts a plain PUT of the bucket (it does not check signatures).
curl -sf -X PUT "http://127.0.0.1:$port/$bucket" >/dev/null
echo "moto $("$venv/bin/pip" show moto | awk '/^Version/ {print $2}') on 127.0.0.1:$port, bucket $bucket (log $log)" >&2
cat <<VARS
export AWS_ENDPOINT=http://127.0.0.1:$port
export AWS_ALLOW_HTTP=true
export AWS_DEFAULT_REGION=us-east-1
export AWS_ACCESS_KEY_ID=commonfate
export AWS_SECRET_ACCESS_KEY=commonfate
export COMMONFATE_TEST_S3_URL=s3://$bucket
VARS
