#!/usr/bin/env bash
# The gating test of docs/demo.md ("The gate with a crop branch that reads the button"): each of
# paper_length.sh's two 50 000-update oracle-crop models (they read the button from a
# ground-truth crop but never trained on their own rollout's crops or without a crop) given
# AtVLA's stage-2 curriculum on the full task's demonstrations (atvla-stage2.json: rollout
# crops and crop dropout ramped in from the start, L_ag on b^gt, 5 000 updates, the demo's
# split seed 0); τ* calibrated on the held-out episodes as `atvla demo train` calibrates it,
# once with the paper's single refined chunk (K_r = 1) and once with the mean of K_r = 4; and
# for each the whole report of `atvla demo` on a models directory holding the committed π0 and
# + registers models, the 50 000-update model as the external-crop row and the continued one as
# AtVLA (models_dir.py; demo/models-50k is the second seed's K_r = 4 directory). Not a test:
# per model about 12 min of training, then per K_r 4 min of calibration and 10 min of report on
# the 2 cores. Needs paper_length.sh's runs. Finished pieces are skipped.
#
#   scripts/demo/over-target/refine_50k.sh     # OUT=runs/over-target, MODELS=demo/models
set -euo pipefail
cd "$(dirname "$0")/../../.."
. scripts/demo/over-target/env.sh
DATA="$OUT/data-full"
[ -f "$DATA/seeds.json" ] || "$B" demo record --out "$DATA" --episodes 2000 --seed-start 0

# refine NAME: paper_length.sh's run NAME (its last checkpoint) continued, calibrated, reported.
refine() {
  local base="$OUT/$1/stage2/phase-a/checkpoints/049700/pretrained_model"
  [ -f "$base/model.safetensors" ] || {
    echo "run scripts/demo/over-target/paper_length.sh first (needs $base)" >&2
    return 1
  }
  local run="$OUT/$1-atvla" tag=${1#run-crop-plain-}
  [ -d "$run/stage2/phase-a/checkpoints/005000" ] ||
    "$B" train --curriculum "$HERE/atvla-stage2.json" --stage all --dataset "$DATA" \
      --boxes "$DATA/boxes.jsonl" --checkpoint "$base" --out "$run" --no-progress --seed 0
  python3 "$HERE/loss_blocks.py" "$run/stage2/phase-a/metrics.jsonl" 0 5000 1000
  local kr cal pol m rep
  for kr in 1 4; do
    cal="$OUT/$1-atvla-calibration-kr$kr" pol="$OUT/$1-atvla-policy-kr$kr"
    m="$OUT/models-$tag-kr$kr" rep="$OUT/report-$tag-kr$kr"
    [ -f "$cal/calibration.json" ] ||
      "$B" calibrate --checkpoint "$run/stage2/phase-a/checkpoints/005000/pretrained_model" \
        --dataset "$DATA" --out "$cal" --out-policy "$pol" --refine-samples "$kr" --seed 0 \
        --no-progress
    python3 "$HERE/models_dir.py" "$MODELS" "$m" "$OUT/$1" "$run" "$cal" "$pol"
    [ -f "$rep/report.md" ] ||
      "$B" demo --models "$m" --out "$rep" --no-progress | tee "$rep.txt"
  done
}
refine run-crop-plain-50k-seed1
refine run-crop-plain-50k
