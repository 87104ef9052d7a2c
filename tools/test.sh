#!/usr/bin/env bash
# The test suite (fast default; add `-m slow` for the long tests). Sets up .venv/ first, and the
# Mesa EGL libraries the headless Blender GPU-drawing test needs (installed when run as root with
# apt, as in CI).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/tools/bootstrap.sh"
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
        && ! dpkg -s libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null 2>&1; then
    echo "neuvol: installing Mesa EGL for the headless GPU test" >&2
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri) >/dev/null \
        || echo "neuvol: could not install Mesa EGL; the GPU drawing test will fail" >&2
fi
cd "$root"
exec "$root/.venv/bin/python" -m pytest "$@"
