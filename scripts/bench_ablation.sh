#!/usr/bin/env bash
# Zero-shot ablations on FAUST dev pairs (training shapes, docs/bench/faust_dev_pairs.txt):
# lanes 1 and 2, the paper's Table 2 and the reference-code choices (tags @ablation-NAME);
# lanes 3 and 4, the speed choices of issue 5, each one change against @speed-base (tags @speed-NAME).
# Usage: scripts/bench_ablation.sh [LANE [bench options...]]; two lanes fit two cores, 0 or no
# argument runs all; further options go to every bench call (e.g. --docs DIR --cache DIR).
# Each variant appends a row to docs/BENCHMARKS.md and writes its summary.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${DIFFUMATCH_DATA:-../shared/data}/FAUST_r"
N="${ABLATION_PAIRS:-4}"
PAIRS=docs/bench/faust_dev_pairs.txt
lane="${1:-0}"
EXTRA=("${@:2}")
run() {  # run LANE TAG METHOD [--zs KEY=VALUE ...]
  local l="$1" tag="$2" method="$3"; shift 3
  if [[ "$lane" != 0 && "$lane" != "$l" ]]; then return; fi
  diffumatch bench --data "$DATA" --method "$method" --pairs "$PAIRS" --limit "$N" --tag "$tag" \
    --resume -q "$@" "${EXTRA[@]}"
}
run 1 ablation-full diffumatch
run 1 ablation-vanilla-sds diffumatch --zs losses=sds
run 1 ablation-mask-sds diffumatch --zs losses=sds --zs final_map=masked
run 1 ablation-mask-zoomout ini-zoomout-diffmask
run 1 ablation-ref-lambda diffumatch --zs lam=0.1
run 1 ablation-masks-every-step diffumatch --zs mask_every=1
run 2 ablation-proper-no-mask diffumatch --zs losses=proper --zs proper_from=raw
run 2 ablation-mask-proper diffumatch --zs losses=proper
run 2 ablation-ref-sds diffumatch --zs sds_style=reference
run 2 ablation-ref-dropout diffumatch --zs net.dropout=0.5
run 2 ablation-mask-samples-32 diffumatch --zs mask_samples=32
run 3 speed-base diffumatch
run 3 speed-float64 diffumatch --zs dtype=float64
run 3 speed-proper-step-1 diffumatch --zs proper_step=1
run 3 speed-per-direction-denoiser diffumatch --zs batch_directions=false
run 4 speed-early-stop diffumatch --zs stop_tol=0.3
run 4 speed-masks-every-step diffumatch --zs mask_every=1
run 4 speed-mask-samples-32 diffumatch --zs mask_samples=32
