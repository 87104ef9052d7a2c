#!/usr/bin/env bash
# Creates .venv/ at the repo root with the pinned requirements and neuvol installed editable.
# Idempotent: reinstalls only when requirements.txt or pyproject.toml changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null 2>&1 || py=python3
stamp="$venv/.neuvol-stamp"
want="$(cat "$root/requirements.txt" "$root/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ ! -x "$venv/bin/python" ]; then
    echo "neuvol: creating $venv" >&2
    "$py" -m venv "$venv"
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "neuvol: installing pinned requirements into $venv (first run takes a few minutes)" >&2
    "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-cache-dir -r "$root/requirements.txt"
    "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps -e "$root"
    echo "$want" > "$stamp"
fi
