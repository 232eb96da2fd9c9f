#!/usr/bin/env bash
# Measure peak RSS and wall time of `atlasmorph register` (the job's pipeline) on the demo and on
# validation cases, for the calibration of service::job_limits::cost_model.
#
#   benches/job_cost/measure.sh OUT VALDIR [CASE...]
#
# OUT: a folder for the runs (created); VALDIR: a validation set (`validation generate --out`);
# CASE: case names under VALDIR/cases (default: every case). ATLASMORPH_BIN defaults to
# target/release/atlasmorph; THREADS (default 2) is passed as --threads; PARAMS names a parameter
# patch (JSON) passed as --params to every run. Prints one tab-separated
# line per run: case, subject shape, peak RSS (KiB, /usr/bin/time -v), wall (s), and the
# registration's own timings from registration.json.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
bin="${ATLASMORPH_BIN:-$root/target/release/atlasmorph}"
threads="${THREADS:-2}"
extra=()
[ -n "${PARAMS:-}" ] && extra=(--params "$PARAMS")
[ $# -ge 2 ] || { echo "usage: $0 OUT VALDIR [CASE...]" >&2; exit 2; }
out="$1"; valdir="$2"; shift 2
[ -x "$bin" ] || { echo "no binary at $bin (cargo build --release --bin atlasmorph)" >&2; exit 2; }
[ -d "$valdir/atlas" ] || { echo "$valdir is not a validation set (no atlas/)" >&2; exit 2; }
mkdir -p "$out"
cases=("$@")
if [ ${#cases[@]} -eq 0 ]; then
    mapfile -t cases < <(ls "$valdir/cases")
fi

run() { # name atlas_dir subject subject_mask
    local name="$1" adir="$2" subj="$3" smask="$4" dir="$out/$1"
    rm -rf "$dir"; mkdir -p "$dir"
    /usr/bin/time -v "$bin" register --atlas-image "$adir/atlas_image.nii.gz" \
        --atlas-mesh "$adir/atlas_mesh.vtk" --atlas-mask "$adir/atlas_mask.nii.gz" \
        --subject "$subj" --subject-mask "$smask" --threads "$threads" "${extra[@]}" --out "$dir/result" \
        > "$dir/register.log" 2> "$dir/time.log"
    local rss wall shape
    rss=$(awk -F': ' '/Maximum resident set size/ {print $2}' "$dir/time.log")
    wall=$(awk -F': ' '/Elapsed \(wall clock\)/ {print $2}' "$dir/time.log" \
        | awk -F: '{ if (NF == 3) print $1 * 3600 + $2 * 60 + $3; else print $1 * 60 + $2 }')
    shape=$("$bin" inspect --json "$subj" | python3 -c 'import json,sys; d=json.load(sys.stdin); d=d[0] if isinstance(d,list) else d; print("x".join(map(str,d.get("shape",[]))), d.get("spacing"))' 2>/dev/null || echo "?")
    local timings
    timings=$(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print(" ".join(f"{k}={v:.2f}" for k,v in r["timings"]))' "$dir/result/registration.json" 2>/dev/null || echo "?")
    printf '%s\t%s\t%s\t%s\t%s\n' "$name" "$shape" "$rss" "$wall" "$timings"
}

demo="$out/demo-inputs"
[ -f "$demo/atlas_mesh.vtk" ] || "$bin" demo --inputs-only --out "$demo" > /dev/null
run demo "$demo" "$demo/subject.nii.gz" "$demo/subject_mask.nii.gz"
for c in "${cases[@]}"; do
    run "$c" "$valdir/atlas" "$valdir/cases/$c/subject.nii.gz" "$valdir/cases/$c/subject_mask.nii.gz"
done
