#!/usr/bin/env bash
# The crop-grounding measurement of docs/demo.md ("Pointing the crop's attention at the
# button"): on the σ = 0 over-target demonstrations of run.sh, the committed π0 post-trained by
# the oracle-crop curriculum with and without λ_ag^c = 1 (eq. ag-loss over the crop's patches
# toward the button, the sidecar's detail_box; external-crop-ground.json, 300 + 11 700 updates;
# the control is external-crop.json cut to the same first 6 000), every checkpoint evaluated
# from the over-target start on seeds 100 000–100 199 beside the committed models; then both at
# 6 000 updates with a second training seed; then λ_ag^c = 4 for 6 000 updates (the λ = 1
# curriculum with the weight changed, written to $OUT). Not a test: about 70 min on 2 cores
# (3 min recording, 9 min + 10 min for the first 6 000 updates of each run with both on the
# machine, 20 more for the grounded run's rest, 17 min for the seed-1 pair, 5 min for λ = 4,
# 7 min of evaluation).
# Finished pieces are skipped, so a rerun continues.
#
#   scripts/demo/over-target/crop_grounding.sh     # OUT=runs/over-target, MODELS=demo/models
set -euo pipefail
cd "$(dirname "$0")/../../.."
. scripts/demo/over-target/env.sh
[ -f "$OUT/data-n0/seeds.json" ] ||
  "$B" demo record --out "$OUT/data-n0" --episodes 2000 --start over-target --expert-noise 0
grep -q detail_box "$OUT/data-n0/boxes.jsonl" || {
  echo "$OUT/data-n0 was recorded before boxes carried detail_box: delete it and rerun" >&2
  exit 1
}
train() { # name curriculum [train flags...]
  local name=$1 cur=$2
  shift 2
  [ -d "$OUT/run-$name/stage2/phase-a/checkpoints/last" ] ||
    "$B" train --curriculum "$HERE/$cur.json" --stage all --dataset "$OUT/data-n0" \
      --boxes "$OUT/data-n0/boxes.jsonl" --checkpoint "$MODELS/pi0" --out "$OUT/run-$name" \
      --no-progress "$@"
}
ckpt() { echo "$OUT/run-$1/stage2/phase-a/checkpoints/$2/pretrained_model"; }

train crop-ground external-crop-ground --save-every 1000
train crop-plain external-crop --phase-steps stage2=5700 --save-every 1000
train crop-ground-seed1 external-crop-ground --phase-steps stage2=5700 --seed 1 --save-every 100000
train crop-plain-seed1 external-crop --phase-steps stage2=5700 --seed 1 --save-every 100000
python3 - "$HERE/external-crop-ground.json" "$OUT/external-crop-ground4.json" <<'PY'
import json, sys
c = json.load(open(sys.argv[1]))
for stage in c["stages"]:
    for phase in stage["phases"]:
        phase["objectives"]["lambda_ag_crop"] = 4.0
c["stages"][1]["phases"][0]["steps"] = 5700
json.dump(c, open(sys.argv[2], "w"), indent=1)
PY
[ -d "$OUT/run-crop-ground4/stage2/phase-a/checkpoints/last" ] ||
  "$B" train --curriculum "$OUT/external-crop-ground4.json" --stage all --dataset "$OUT/data-n0" \
    --boxes "$OUT/data-n0/boxes.jsonl" --checkpoint "$MODELS/pi0" --out "$OUT/run-crop-ground4" \
    --no-progress --save-every 1000
{
  evaluate committed-pi0 "$MODELS/pi0" pi0
  evaluate committed-pi0-mean4 "$MODELS/pi0" atvla
  evaluate committed-oracle "$MODELS/external-crop" external-crop
  for c in 001000 002000 003000 004000 005000 005700; do
    evaluate "plain-$c" "$(ckpt crop-plain "$c")" external-crop
  done
  for c in 001000 002000 003000 004000 005000 006000 008000 010000 011700; do
    evaluate "ground-$c" "$(ckpt crop-ground "$c")" external-crop
  done
  # A second training seed of both, at 6 000 updates.
  evaluate ground-seed1 "$(ckpt crop-ground-seed1 005700)" external-crop
  evaluate plain-seed1 "$(ckpt crop-plain-seed1 005700)" external-crop
  # λ_ag^c = 4 (1 300 / 3 300 / 5 300 / 6 000 crop updates).
  for c in 001000 003000 005000 005700; do
    evaluate "ground4-$c" "$(ckpt crop-ground4 "$c")" external-crop
  done
  echo "paired training loss L_π0 (λ_ag^c·L_ag^c taken off), grounded (A) against plain (B):"
  python3 "$HERE/paired_loss.py" "$OUT/run-crop-ground/stage2/phase-a/metrics.jsonl" \
    "$OUT/run-crop-plain/stage2/phase-a/metrics.jsonl" 1
} | tee "$OUT/crop-grounding.txt"
