#!/usr/bin/env bash
# The test suite. Sets up .venv/ first, and the Mesa EGL libraries the headless Blender
# GPU-drawing test needs (installed when run as root with apt, as in CI).
#
# By default the fast suite in bpy 5.0 (pyproject's `-m 'not slow'`: 8 min 20 s on 2 idle cores).
# In CI (CI=true) the full run: the slow tests too (the release zip installed in bpy 4.2, 4.5 and
# 5.0, the emulator's whole kernel matrix, the 40k-asset fuzz, the long trainings), and
# tests/blender's default set again in bpy 4.2 and 4.5 (tools/release_envs.py). NEUVOL_BLENDERS=4.2,4.5 (or all)
# runs the older Blenders locally; pytest arguments pass through (`-m slow`, a test path, ...).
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
full=()
[ "${CI:-}" = true ] && full=(-m "")  # every test, slow ones included (a later -m of the caller wins)
status=0
"$root/.venv/bin/python" -m pytest "${full[@]}" "$@" || status=$?
# The Blender tests again in the older Blenders the manifest promises (the main run has bpy 5.0):
# all of them in CI, or those NEUVOL_BLENDERS names (e.g. 4.2,4.5 or all).
chosen="${NEUVOL_BLENDERS:-$([ "${CI:-}" = true ] && echo all || echo 5.0)}"
[ "$chosen" = all ] && chosen="4.2,4.5"
for series in ${chosen//,/ }; do
    [ "$series" = 5.0 ] && continue
    python="$("$root/.venv/bin/python" "$root/tools/release_envs.py" "dev-blender-$series")"
    echo "neuvol: tests/blender in bpy $series ($python)" >&2
    "$python" -m pytest -p no:cacheprovider tests/blender "$@" || status=$?  # the slow ones ran in 5.0
done
exit $status
