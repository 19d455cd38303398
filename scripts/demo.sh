#!/usr/bin/env bash
# Set up the environment and run the demo: generate a licence-free pair of meshes
# (a lumpy creature and a bent, re-tessellated copy) and match them with the CLI.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup_env.sh"
venv="${DIFFUMATCH_VENV:-$here/.venv}"
out="${1:-$here/demo_out}"
"$venv/bin/diffumatch" demo-meshes "$out"
"$venv/bin/diffumatch" match "$out/creature_source.off" "$out/creature_target.off" -o "$out/match.npz"
"$venv/bin/python" - "$out" <<'PY'
import sys, numpy as np
from diffumatch.demo import demo_pair
from diffumatch.mesh import face_areas
vs, fs, vt, ft, gt = demo_pair()
p2p = np.load(sys.argv[1] + "/match.npz")["p2p"]
err = np.linalg.norm(vs[p2p] - vs[gt], axis=1).mean() / np.sqrt(face_areas(vs, fs).sum())
print(f"demo: mean 3D error vs the analytic map = {100 * err:.2f} % of sqrt(source area)")
PY
