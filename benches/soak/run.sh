#!/usr/bin/env bash
# The 10-minute soak (not a test; benches/soak/README.md). Builds the release binary and the soak
# client, starts `atlasmorph serve` (SQLite, 1 worker) on a loopback port, runs the client against
# it and prints its figures. Usage: benches/soak/run.sh [SECONDS] [CLIENTS]  (default 600 100).
set -euo pipefail
cd "$(dirname "$0")/../.."
SECONDS_TO_RUN=${1:-600}
CLIENTS=${2:-100}
# SOAK_SKIP_BUILD=1: use the binaries already in target/release.
[ -n "${SOAK_SKIP_BUILD:-}" ] || cargo build --release --bin atlasmorph --example soak >/dev/null
BIN=$PWD/target/release/atlasmorph
SOAK=$PWD/target/release/examples/soak
DIR=$(mktemp -d)
OUT=${SOAK_OUT:-$PWD/target/soak}
mkdir -p "$OUT"
trap 'kill $PID 2>/dev/null || true; wait $PID 2>/dev/null || true; rm -rf "$DIR"' EXIT
"$BIN" demo --inputs-only --out "$DIR/in" >/dev/null
# All clients act as the loopback tenant `local`: its request rate limit (50/s) would answer most
# of them 429, so it is off here (tests/api/rate_limit.rs covers it).
ATLASMORPH_TENANT_REQUESTS_PER_SECOND=0 RUST_LOG=warn \
  "$BIN" serve --listen 127.0.0.1:0 --data-dir "$DIR/data" >"$DIR/out.txt" 2>"$OUT/server.log" &
PID=$!
for _ in $(seq 300); do grep -q listening "$DIR/out.txt" 2>/dev/null && break; sleep 0.1; done
BASE=$(sed -n 's/^atlasmorph listening on //p' "$DIR/out.txt")
until curl -sf "$BASE/readyz" >/dev/null; do sleep 0.2; done
echo "soak: release binary, pid $PID, $BASE, $CLIENTS clients, $SECONDS_TO_RUN s, load before: $(cut -d' ' -f1-3 /proc/loadavg)"
"$SOAK" --base "$BASE" --pid "$PID" --subject "$DIR/in/subject.nii.gz" --clients "$CLIENTS" \
  --seconds "$SECONDS_TO_RUN" --json "$OUT/soak.json" | tee "$OUT/soak.txt"
echo "server still answering: $(curl -s -o /dev/null -w '%{http_code}' "$BASE/healthz"); server log lines at warn or above: $(wc -l <"$OUT/server.log")"
echo "figures: $OUT/soak.txt, $OUT/soak.json"
