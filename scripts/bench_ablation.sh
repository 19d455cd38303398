#!/usr/bin/env bash
# Zero-shot ablation (paper Table 2) and the reference-code choices on FAUST dev pairs
# (training shapes, docs/bench/faust_dev_pairs.txt). Usage: scripts/bench_ablation.sh [LANE]
# LANE 1 or 2 runs half of the variants (two lanes fit two cores); no argument runs all.
# Each variant appends a row to docs/BENCHMARKS.md (tag @ablation-NAME) and writes its summary.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${DIFFUMATCH_DATA:-../shared/data}/FAUST_r"
N="${ABLATION_PAIRS:-6}"
PAIRS=docs/bench/faust_dev_pairs.txt
lane="${1:-0}"
run() {  # run LANE NAME METHOD [--zs KEY=VALUE ...]
  local l="$1" name="$2" method="$3"; shift 3
  if [[ "$lane" != 0 && "$lane" != "$l" ]]; then return; fi
  diffumatch bench --data "$DATA" --method "$method" --pairs "$PAIRS" --limit "$N" --tag "ablation-$name" \
    --resume -q "$@"
}
run 1 full diffumatch
run 1 vanilla-sds diffumatch --zs losses=sds
run 1 mask-sds diffumatch --zs losses=sds --zs final_map=masked
run 1 mask-zoomout ini-zoomout-diffmask
run 1 ref-lambda diffumatch --zs lam=0.1
run 1 masks-every-step diffumatch --zs mask_every=1
run 2 proper-no-mask diffumatch --zs losses=proper --zs proper_from=raw
run 2 mask-proper diffumatch --zs losses=proper
run 2 ref-sds diffumatch --zs sds_style=reference
run 2 ref-dropout diffumatch --zs net.dropout=0.5
run 2 mask-samples-32 diffumatch --zs mask_samples=32
