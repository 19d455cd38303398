#!/usr/bin/env bash
# The engine's unit tests on numpy 1.26 (what Blender 4.5 / 5.0's bpy pins), in their own
# venv (.venv-np126); the main suite runs on numpy 2.x. Blender-side tests are left to
# scripts/test.sh. Used by .ci/run.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${DIFFUMATCH_NP126_VENV:-$here/.venv-np126}"
py="${PYTHON:-python3}"
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
stamp="$venv/.diffumatch-installed"
if [ ! -f "$stamp" ] || [ "$here/engine/pyproject.toml" -nt "$stamp" ]; then
  echo "[setup] installing torch 2.13.0 (CPU), numpy 1.26.4 and the engine into $venv"
  "$venv/bin/python" -m pip install -q "torch==2.13.0" "numpy==1.26.4"
  "$venv/bin/python" -m pip install -q -e "$here/engine[test]" "numpy==1.26.4"
  touch "$stamp"
fi
"$venv/bin/python" -c "import numpy; assert numpy.__version__.startswith('1.26'), numpy.__version__"
cd "$here"
exec "$venv/bin/python" -m pytest -q tests/test_mesh.py tests/test_spectral.py tests/test_fmaps.py \
  tests/test_diffusionnet.py tests/test_outputs.py tests/test_align.py tests/test_zeroshot.py tests/test_prior.py "$@"
