#!/usr/bin/env bash
# Run the benchmark rows quoted in docs/BENCHMARKS.md: METHOD over FAUST_r, SCAPE_a, TOSCA_r (all pairs).
# Usage: scripts/bench_all.sh METHOD [extra diffumatch bench args...]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${DIFFUMATCH_VENV:-$here/.venv}"
data="${DIFFUMATCH_DATA:-$here/../shared/data}"
method="$1"; shift
cd "$here"
for set in FAUST_r SCAPE_a TOSCA_r; do
  "$venv/bin/diffumatch" bench --data "$data/$set" --method "$method" --out "bench_out/${set}__${method}" --resume "$@"
done
