#!/usr/bin/env bash
# Creates the validation harness's Python venv (default target/validation-venv at the repo root,
# override with VALIDATION_VENV) and installs the pinned packages of requirements.txt from PyPI.
# Idempotent: when the venv already holds exactly these pins it returns at once.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${VALIDATION_VENV:-$root/target/validation-venv}"
req="$here/requirements.txt"
stamp="$venv/.requirements.sha256"
want="$(sha256sum "$req" | cut -d' ' -f1)"
if [[ -x "$venv/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    echo "validation venv up to date: $venv"
    exit 0
fi
py="${PYTHON:-python3}"
command -v "$py" >/dev/null || { echo "setup.sh: $py not found (set PYTHON=...)" >&2; exit 2; }
"$py" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 9) else 1)' \
    || { echo "setup.sh: Python >= 3.9 needed, got $("$py" --version 2>&1)" >&2; exit 2; }
[[ -x "$venv/bin/python" ]] || "$py" -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req"
"$venv/bin/python" -c 'import itk, SimpleITK, numpy, meshio; itk.ElastixRegistrationMethod' >/dev/null
echo "$want" > "$stamp"
echo "validation venv ready: $venv"
"$venv/bin/python" -m pip freeze --disable-pip-version-check | grep -iE '^(itk-elastix|itk|simpleitk|numpy|meshio)=='
