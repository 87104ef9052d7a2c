#!/usr/bin/env bash
# The test suite (fast default; add `-m slow` for the long tests). Sets up .venv/ first.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/tools/bootstrap.sh"
cd "$root"
exec "$root/.venv/bin/python" -m pytest "$@"
