#!/usr/bin/env bash
# Set up the environment and run the test suite.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup_env.sh"
venv="${DIFFUMATCH_VENV:-$here/.venv}"
cd "$here"
exec "$venv/bin/python" -m pytest -q tests "$@"
