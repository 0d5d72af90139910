#!/usr/bin/env bash
# Loads the dashboard (GET /) in headless Chromium and checks the expected elements.
#
#   apt-get install -y chromium          # Debian's package: /usr/bin/chromium
#   cargo build --release --bins
#   scripts/check_dashboard.sh [OUT_DIR]
#
# Starts a server on a temporary data directory with an untrained tiny model, lets a sim
# worker do 20 interactions (the scheduler retrains after 10), then has Chromium render the
# page: the DOM it built must hold the summary, the interactions table with the 12 most recent rows whose
# overlay images are served, the model versions, the training runs and the AP curve.
# Writes OUT_DIR/dashboard.png (a screenshot) and OUT_DIR/dashboard.html (the DOM).
set -euo pipefail
bin=${COMMONFATE_BIN:-target/release/commonfate}
chromium=${CHROMIUM:-/usr/bin/chromium}
out=${1:-$(mktemp -d)}
mkdir -p "$out"
work=$(mktemp -d)
trap 'kill "${server:-}" 2>/dev/null || true; rm -rf "$work"' EXIT

"$bin" sim dataset --split val --count 1 --out "$work/probe" >/dev/null 2>&1
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
RUST_LOG=warn "$bin" serve --data "$work/data" --addr "127.0.0.1:$port" \
  --update-interval 10 --train-preset tiny --train-steps 3 --train-batch 8 >"$work/server.log" 2>&1 &
server=$!
for _ in $(seq 50); do curl -sf "http://127.0.0.1:$port/healthz" >/dev/null && break; sleep 0.2; done
RUST_LOG=warn "$bin" work --server "http://127.0.0.1:$port" --seed 1 --interactions 20 \
  --quiet --spool "$work/spool" >/dev/null 2>&1
for _ in $(seq 100); do
  curl -s "http://127.0.0.1:$port/training" | grep -q '"state":"running"' || break
  sleep 0.2
done

flags=(--headless --no-sandbox --disable-gpu --disable-quic --no-first-run
  --disable-background-networking --disable-component-update --disable-sync
  --user-data-dir="$work/chrome" --virtual-time-budget=5000)
"$chromium" "${flags[@]}" --dump-dom "http://127.0.0.1:$port/" >"$out/dashboard.html" 2>/dev/null
"$chromium" "${flags[@]}" --window-size=1280,1600 --screenshot="$out/dashboard.png" \
  "http://127.0.0.1:$port/" >/dev/null 2>&1

fail=0
check() { if grep -q -- "$1" "$out/dashboard.html"; then echo "ok   $2"; else echo "FAIL $2"; fail=1; fi; }
check 'id="summary"' "summary line"
check "20 interactions" "interaction count"
check 'id="active-model"' "active model"
check 'id="interactions"' "interactions table"
check 'pick_overlay' "label overlays"
check 'id="models"' "model versions table"
check 'id="training"' "training runs table"
check 'id="ap-curve"' "AP curve (SVG)"
models=$(grep -o 'class="model"' "$out/dashboard.html" | wc -l)
if [ "$models" -ge 1 ]; then echo "ok   $models model version rows"; else echo "FAIL no model version row"; fail=1; fi
rows=$(grep -o 'class="interaction"' "$out/dashboard.html" | wc -l)
if [ "$rows" -eq 12 ]; then echo "ok   12 most recent interaction rows"; else echo "FAIL $rows interaction rows"; fail=1; fi
# Every overlay the page links to is served as a PNG.
for src in $(grep -o '/interactions/[0-9]*/cameras/[0-9]*/[a-z_]*overlay' "$out/dashboard.html" | sort -u); do
  ct=$(curl -s -o /dev/null -w '%{content_type}' "http://127.0.0.1:$port$src")
  [ "$ct" = "image/png" ] || { echo "FAIL $src is $ct"; fail=1; }
done
echo "screenshot: $out/dashboard.png"
exit $fail
