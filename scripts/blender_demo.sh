#!/usr/bin/env bash
# The Blender demo, headless: build the extension, install it into a private Blender user
# folder, generate licence-free inputs (Suzanne and a posed, re-tessellated copy), match
# them with the extension's batch script (UV checker + colour gradient + ARAP), and write
# OUT/result.blend and OUT/diffumatch_blender_demo.png.
# Uses the PyPI bpy module (.venv-blender) unless $BLENDER names a Blender binary.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup_env.sh"
venv="${DIFFUMATCH_VENV:-$here/.venv}"
bvenv="${DIFFUMATCH_BLENDER_VENV:-$here/.venv-blender}"
out="$(mkdir -p "${1:-$here/demo_out/blender}" && cd "${1:-$here/demo_out/blender}" && pwd)"
method="${DIFFUMATCH_DEMO_METHOD:-ini-zoomout-resolvent}"
export BLENDER_USER_RESOURCES="$out/blender_user" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
if [ -n "${BLENDER:-}" ]; then
  blender() { "$BLENDER" -b --factory-startup -noaudio --python-exit-code 1 -P "$1" -- "${@:2}"; }
  run() { "$BLENDER" -b -noaudio --python-exit-code 1 -P "$1" -- "${@:2}"; }
else
  blender() { "$bvenv/bin/python" "$1" -- "${@:2}"; }
  run() { "$bvenv/bin/python" "$1" "${@:2}"; }
fi
"$venv/bin/python" "$here/build.py" --out "$out/dist" --blender-python "$bvenv/bin/python"
blender "$here/scripts/blender_demo.py" install "$out"/dist/diffumatch-*.zip
blender "$here/scripts/blender_demo.py" scene "$out/scene.blend"
start=$(date +%s)
run "$BLENDER_USER_RESOURCES/extensions/user_default/diffumatch/batch.py" --blend "$out/scene.blend" \
  --source Suzanne --target Suzanne_posed --uv --colors --arap --method "$method" \
  --engine-python "$venv/bin/python" --out "$out/result.blend"
blender "$here/scripts/blender_demo.py" render "$out/result.blend" "$out/diffumatch_blender_demo.png" \
  "(match + write-back: $(( $(date +%s) - start )) s)"
echo "demo: open $out/result.blend; picture: $out/diffumatch_blender_demo.png"
