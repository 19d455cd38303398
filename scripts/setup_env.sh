#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install the engine.
# torch is pinned to 2.13.0: on these machines that resolves to a CPU wheel; a looser
# requirement would pull a multi-GB CUDA build.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${DIFFUMATCH_VENV:-$here/.venv}"
py="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv"
  "$py" -m venv "$venv"
fi
stamp="$venv/.diffumatch-installed"
if [ ! -f "$stamp" ] || [ "$here/engine/pyproject.toml" -nt "$stamp" ]; then
  echo "[setup] installing torch 2.13.0 (CPU) and the engine"
  "$venv/bin/python" -m pip install -q --upgrade pip
  "$venv/bin/python" -m pip install -q "torch==2.13.0"
  "$venv/bin/python" -m pip install -q -e "$here/engine[test]"
  touch "$stamp"
fi

# Blender for the extension's tests and demo: the PyPI bpy module in its own venv. bpy 4.2
# (the oldest Blender the extension supports, an LTS) needs Python 3.11 exactly.
# DIFFUMATCH_SKIP_BLENDER=1 skips it (the Blender tests then skip, except under CI).
# DIFFUMATCH_BPY_PIN picks another release, e.g. "bpy==5.0.1" with its own
# DIFFUMATCH_BLENDER_VENV (4.5 and 5.0 pin numpy < 2; the engine keeps its own venv).
bvenv="${DIFFUMATCH_BLENDER_VENV:-$here/.venv-blender}"
bpy_pin="${DIFFUMATCH_BPY_PIN:-bpy==4.2.23}"
if [ -z "${DIFFUMATCH_SKIP_BLENDER:-}" ] && [ ! -f "$bvenv/.bpy-installed-$bpy_pin" ]; then
  bpy_base="${BLENDER_PYTHON_BASE:-$(command -v python3.11 || true)}"
  if [ -z "$bpy_base" ]; then
    echo "[setup] no python3.11 found: skipping the bpy module (set BLENDER_PYTHON_BASE)" >&2
  else
    echo "[setup] installing $bpy_pin into $bvenv (Python 3.11, ~370 MB)"
    [ -x "$bvenv/bin/python" ] || "$bpy_base" -m venv "$bvenv"
    "$bvenv/bin/python" -m pip install -q --disable-pip-version-check "$bpy_pin"
    touch "$bvenv/.bpy-installed-$bpy_pin"
  fi
fi
