#!/usr/bin/env bash
# Service benchmark (not a test; issue 5 §8). Prints:
#  1. latency of GET /v1/jobs/{id} under 100 concurrent clients (wrk) while registrations keep
#     every core busy;
#  2. the server's resident-memory growth while it accepts a 500 MB NIfTI upload.
# Needs wrk (apt-get install wrk), curl and python3. Usage: [PROFILE=release] benches/service_load.sh
set -euo pipefail
cd "$(dirname "$0")/.."
command -v wrk >/dev/null || { echo "wrk is not installed (apt-get install wrk)" >&2; exit 1; }
# The dev profile is optimised (opt-level 3) and shared with the tests; PROFILE=release for the shipped build.
PROFILE=${PROFILE:-dev}
cargo build --profile "$PROFILE" --bin atlasmorph >/dev/null
BIN=$PWD/target/$([ "$PROFILE" = dev ] && echo debug || echo "$PROFILE")/atlasmorph
DIR=$(mktemp -d)
trap 'kill $PID 2>/dev/null || true; rm -rf "$DIR"' EXIT
"$BIN" demo --inputs-only --out "$DIR/in" >/dev/null
"$BIN" serve --listen 127.0.0.1:0 --data-dir "$DIR/data" >"$DIR/out.txt" 2>"$DIR/server.log" &
PID=$!
for _ in $(seq 100); do grep -q listening "$DIR/out.txt" 2>/dev/null && break; sleep 0.1; done
BASE=$(sed -n 's/^atlasmorph listening on //p' "$DIR/out.txt")
until curl -sf "$BASE/readyz" >/dev/null; do sleep 0.2; done
json() { python3 -c "import json,sys; print(json.load(sys.stdin)$1)"; }

VOL=$(curl -sf -H 'content-type: application/octet-stream' --data-binary @"$DIR/in/subject.nii.gz" "$BASE/v1/volumes" | json '["volumes"][0]["id"]')
for _ in $(seq 16); do
  JOB=$(curl -sf -H 'content-type: application/json' -d "{\"atlas_id\":\"demo-tongue\",\"subject_volume_id\":\"$VOL\"}" "$BASE/v1/jobs" | json '["id"]')
done
FIRST=$(curl -sf "$BASE/v1/jobs?limit=200" | json '["jobs"][-1]["id"]')
until [ "$(curl -sf "$BASE/v1/jobs/$FIRST" | json "[\"state\"]")" != queued ]; do sleep 0.1; done
echo "== GET /v1/jobs/{id}, 100 connections, 2 wrk threads, 15 s, registrations running (load: $(cut -d' ' -f1 /proc/loadavg))"
wrk -t2 -c100 -d15s --latency "$BASE/v1/jobs/$JOB" | sed -n '/Latency Distribution/,/Requests\/sec/p'
echo "jobs still running or queued after the run: $(curl -sf "$BASE/v1/jobs?state=running" | json '["jobs"].__len__()') running, $(curl -sf "$BASE/v1/jobs?state=queued" | json '["jobs"].__len__()') queued"
for j in $(curl -sf "$BASE/v1/jobs?limit=200" | python3 -c 'import json,sys; [print(j["id"]) for j in json.load(sys.stdin)["jobs"] if j["state"] in ("queued","running")]'); do
  curl -sf -X POST "$BASE/v1/jobs/$j/cancel" >/dev/null || true
done
sleep 2

echo "== 500 MB NIfTI upload (float32 512x512x500)"
python3 - "$DIR/big.nii" <<'PY'
import struct, sys
h = bytearray(352)
struct.pack_into('<i', h, 0, 348)
struct.pack_into('<8h', h, 40, 3, 512, 512, 500, 1, 1, 1, 1)
struct.pack_into('<hh', h, 70, 16, 32)
struct.pack_into('<4f', h, 76, 1, 1, 1, 1)
struct.pack_into('<f', h, 108, 352)
h[344:348] = b'n+1\0'
with open(sys.argv[1], 'wb') as f:
    f.write(h)
    f.truncate(352 + 512 * 512 * 500 * 4)
PY
rss() { awk '/VmRSS/ {print $2}' /proc/$PID/status; }
BEFORE=$(rss); PEAK=$BEFORE
curl -sf -o "$DIR/up.json" -H "content-type: application/octet-stream" -X POST -T "$DIR/big.nii" "$BASE/v1/volumes" &
CURL=$!
while kill -0 $CURL 2>/dev/null; do R=$(rss); [ "$R" -gt "$PEAK" ] && PEAK=$R; sleep 0.05; done
wait $CURL
echo "stored: $(json '["volumes"][0]["shape"]' < "$DIR/up.json"), $(json '["volumes"][0]["bytes"]' < "$DIR/up.json") bytes"
echo "server RSS before ${BEFORE} kB, peak ${PEAK} kB: growth $(( (PEAK - BEFORE) / 1024 )) MB"
