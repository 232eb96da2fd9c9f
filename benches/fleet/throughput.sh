#!/usr/bin/env bash
# End-to-end throughput of a fleet (issue 12, item 7): jobs per hour of the demo case (the built-in
# atlas on the demo subject, default tongue parameters) with 1 and with 2 worker processes beside
# an API process, on PostgreSQL (127.0.0.1:5432, trust auth) and one blob folder. The machine's
# cores are shared: 1 worker × all threads against 2 workers × half the threads each.
# Usage: benches/fleet/throughput.sh [JOBS]   (default 8; uses target/release/atlasmorph)
set -euo pipefail
cd "$(dirname "$0")/../.."
JOBS=${1:-8}
BIN=$PWD/target/release/atlasmorph
[ -x "$BIN" ] || { echo "build it first: cargo build --release --bin atlasmorph" >&2; exit 1; }
CORES=$(nproc)
json() { python3 -c "import json,sys; d=json.load(sys.stdin); print(d$1)"; }
run() {
  local workers=$1 dir db pids=() t0 t1
  dir=$(mktemp -d)
  db="atlasmorph_tp_$(date +%s%N)"
  psql -q -h 127.0.0.1 -U postgres -d test -c "CREATE DATABASE $db" >/dev/null
  export ATLASMORPH_DATABASE_URL="postgres://postgres@127.0.0.1:5432/$db"
  "$BIN" demo --inputs-only --out "$dir/in" >/dev/null
  "$BIN" serve --listen 127.0.0.1:0 --workers 0 --data-dir "$dir" >"$dir/out.txt" 2>"$dir/api.log" &
  pids+=($!)
  for _ in $(seq 200); do grep -q listening "$dir/out.txt" 2>/dev/null && break; sleep 0.1; done
  local base
  base=$(sed -n 's/^atlasmorph listening on //p' "$dir/out.txt")
  until curl -sf "$base/readyz" >/dev/null; do sleep 0.2; done
  local vol items
  vol=$(curl -sf -H 'content-type: application/octet-stream' --data-binary @"$dir/in/subject.nii.gz" "$base/v1/volumes" | json '["volumes"][0]["id"]')
  items=$(python3 -c "import json; print(json.dumps([{'subject_volume_id': '$vol'}] * $JOBS))")
  for w in $(seq "$workers"); do
    "$BIN" worker --concurrency 1 --threads $((CORES / workers)) --data-dir "$dir" 2>"$dir/worker-$w.log" &
    pids+=($!)
  done
  t0=$(date +%s.%N)
  local batch
  batch=$(curl -sf -H 'content-type: application/json' \
    -d "{\"atlas_id\":\"demo-tongue\",\"priority\":\"interactive\",\"items\":$items}" "$base/v1/batches" | json '["id"]')
  until [ "$(curl -sf "$base/v1/batches/$batch" | json '["ended"]')" = True ]; do sleep 0.2; done
  t1=$(date +%s.%N)
  local ok
  ok=$(curl -sf "$base/v1/batches/$batch" | json '["counts"]["succeeded"]')
  python3 -c "s=$t1-$t0; print(f'$workers worker process(es) x $((CORES / workers)) threads: $ok/$JOBS jobs in {s:.1f} s = {$ok/s*3600:.0f} jobs/hour')"
  kill "${pids[@]}" 2>/dev/null || true
  wait 2>/dev/null || true
  psql -q -h 127.0.0.1 -U postgres -d test -c "DROP DATABASE $db" >/dev/null || true
  rm -rf "$dir"
}
run 1
run 2
