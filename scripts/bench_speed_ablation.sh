#!/usr/bin/env bash
# Zero-shot speed choices (issue 5): each row changes one of them on the FAUST dev pairs
# (training shapes, docs/bench/faust_dev_pairs.txt), against the defaults (row @speed-base).
# Usage: scripts/bench_speed_ablation.sh [LANE [bench options...]]; LANE 1 or 2 runs half of the
# rows (two lanes fit two cores), 0 or nothing runs all; further options go to every bench call
# (e.g. --docs DIR --cache DIR). Each row appends to docs/BENCHMARKS.md (tag @speed-NAME).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${DIFFUMATCH_DATA:-../shared/data}/FAUST_r"
N="${ABLATION_PAIRS:-4}"
PAIRS=docs/bench/faust_dev_pairs.txt
lane="${1:-0}"
EXTRA=("${@:2}")
run() {  # run LANE NAME [--zs KEY=VALUE ...]
  local l="$1" name="$2"; shift 2
  if [[ "$lane" != 0 && "$lane" != "$l" ]]; then return; fi
  diffumatch bench --data "$DATA" --method diffumatch --pairs "$PAIRS" --limit "$N" --tag "speed-$name" \
    --resume -q "$@" "${EXTRA[@]}"
}
run 1 base
run 1 float64 --zs dtype=float64
run 1 proper-step-1 --zs proper_step=1
run 1 per-direction-denoiser --zs batch_directions=false
run 2 early-stop --zs stop_tol=0.3
run 2 masks-every-step --zs mask_every=1
run 2 mask-samples-32 --zs mask_samples=32
