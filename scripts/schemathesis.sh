#!/usr/bin/env bash
# Property-based API check of a real server against its own OpenAPI document
# (schemathesis from PyPI): no 5xx, every status and content type documented, every
# response body matching its schema. Bounded: a fixed number of examples per operation and
# a wall-clock budget.
#
#   scripts/schemathesis.sh            # uses target/debug/commonfate
#   COMMONFATE_BIN=target/release/commonfate EXAMPLES=200 scripts/schemathesis.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${COMMONFATE_BIN:-target/debug/commonfate}
EXAMPLES=${EXAMPLES:-40}
MAX_TIME=${MAX_TIME:-300}
SCHEMATHESIS=${SCHEMATHESIS:-schemathesis==4.32.5}

if ! python3 -c "import schemathesis.cli" >/dev/null 2>&1; then
  python3 -m pip install -q "$SCHEMATHESIS"
fi
# Its console script through the interpreter: no dependence on PATH or pyenv shims.
st() {
  python3 -c 'import sys; from schemathesis.cli import schemathesis; sys.argv[0] = "st"; sys.exit(schemathesis())' "$@"
}

work=$(mktemp -d)
server=""
cleanup() {
  [ -n "$server" ] && kill "$server" 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

# A tiny model so that POST /segment answers with proposals, not 503.
"$BIN" sim dataset --split val --out "$work/val" >/dev/null
"$BIN" train --coco "$work/val" --out "$work/model" --preset tiny --steps 2 >/dev/null

"$BIN" serve --data "$work/data" --addr 127.0.0.1:0 --model "$work/model" \
  >"$work/stdout" 2>"$work/server.log" &
server=$!
for _ in $(seq 100); do
  grep -q "listening on" "$work/stdout" 2>/dev/null && break
  sleep 0.2
done
url=$(sed -n 's/^commonfate listening on //p' "$work/stdout" | head -1)
[ -n "$url" ] || { echo "server did not start"; cat "$work/server.log"; exit 1; }
echo "schemathesis against $url ($EXAMPLES examples per operation, at most $MAX_TIME s)"

# schemathesis keeps its cache in the working directory: the temporary one.
(cd "$work" && st run "$url/openapi.json" \
  --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance \
  --max-examples "$EXAMPLES" --max-time "$MAX_TIME" --workers 1 --seed 1 \
  --request-timeout 60 --no-color --suppress-health-check all)
kill -0 "$server" || { echo "the server died during the run"; tail -50 "$work/server.log"; exit 1; }
