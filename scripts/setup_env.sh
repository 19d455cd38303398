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
