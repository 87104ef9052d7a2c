#!/usr/bin/env bash
# The main job on the embedded default volume: compress neghip 66^3 into a neural asset, measure
# it against the original, and render the asset and the original side by side into out/demo/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/tools/bootstrap.sh"
nv="$root/.venv/bin/neuvol"
src="$root/examples/data/neghip_66x66x66_uint8.raw"
out="$root/out/demo"
mkdir -p "$out"
"$nv" compress "$src" -o "$out/neghip.nvol" --ratio 10 --time-limit "${NEUVOL_DEMO_SECONDS:-80}"
"$nv" evaluate "$out/neghip.nvol" "$src"
"$nv" render "$out/neghip.nvol" -o "$out/neghip_asset.png" --tf fire --width 384 --height 384
"$nv" render "$src" -o "$out/neghip_reference.png" --tf fire --width 384 --height 384
"$nv" compare-render "$out/neghip.nvol" "$src" --views 4 --tf fire --width 256 --height 256
echo "demo: asset, renders and numbers are in $out"
