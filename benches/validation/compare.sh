#!/usr/bin/env bash
# Side-by-side validation: atlasmorph vs elastix on every case of a validation set and on the two
# real pairs (lung CT, brain MRI), one after the other in one run. See README.md beside this file.
#
#   benches/validation/compare.sh [VALDIR] [compare.py flags: --cases a,b --skip-elastix --no-real --out DIR]
#
# VALDIR: the generator's output (atlas/ + cases/); default $VALDIR, else target/validation (if it
# exists), else only the real pairs. ATLASMORPH_BIN: the binary (default target/release/atlasmorph,
# built with `cargo build --release` when missing; with CARGO_BUILD_LOCK=FILE, under `flock FILE`).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
"$here/setup.sh" >&2
venv="${VALIDATION_VENV:-$root/target/validation-venv}"

valdir="${VALDIR:-}"
if [[ $# -gt 0 && "$1" != -* ]]; then valdir="$1"; shift; fi
if [[ -z "$valdir" && -d "$root/target/validation/cases" ]]; then valdir="$root/target/validation"; fi
if [[ -n "$valdir" && ! -d "$valdir/cases" ]]; then
    echo "compare.sh: $valdir is not a validation set (no cases/ folder)" >&2; exit 2
fi

bin="${ATLASMORPH_BIN:-$root/target/release/atlasmorph}"
if [[ ! -x "$bin" ]]; then
    if [[ -n "${ATLASMORPH_BIN:-}" ]]; then echo "compare.sh: ATLASMORPH_BIN=$bin is not an executable" >&2; exit 2; fi
    echo "compare.sh: building $bin (cargo build --release)" >&2
    lock=(); [[ -n "${CARGO_BUILD_LOCK:-}" ]] && command -v flock >/dev/null && lock=(flock "$CARGO_BUILD_LOCK")
    (cd "$root" && "${lock[@]}" cargo build --release --bin atlasmorph) >&2
fi

args=(--bin "$bin")
[[ -n "$valdir" ]] && args+=(--valdir "$valdir")
exec "$venv/bin/python" "$here/compare.py" "${args[@]}" "$@"
