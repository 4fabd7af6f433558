#!/usr/bin/env bash
# The paper-length measurement of docs/demo.md ("50 000 crop updates"): the oracle-crop control
# of crop_grounding.sh (the committed π0, external-crop.json on the σ = 0 over-target
# demonstrations, no λ_ag^c: the paper's recipe) run to the paper's 10 000 + 40 000 crop
# updates (stage 1 300, stage 2 49 700), a checkpoint every 5 000, evaluated with the oracle
# crop from the over-target start on seeds 100 000–100 199 beside the committed π0 (one sample,
# mean of 4); the last checkpoint also on seeds 200 000–200 199 and from the full task's start,
# and run as AtVLA there (forced, gate closed, calibrated τ*, a random gate at τ*'s rate); then
# a second training seed. Its first 6 000 updates are crop_grounding.sh's control (the
# same seed, batches, noise and times, up to float rounding). Not a test: about 0.045 s per
# update alone on 2 cores (38 min per run), a minute per evaluation. Finished pieces are
# skipped and an interrupted run resumes from its last checkpoint.
#
#   scripts/demo/over-target/paper_length.sh     # OUT=runs/over-target, MODELS=demo/models
set -euo pipefail
cd "$(dirname "$0")/../../.."
. scripts/demo/over-target/env.sh
[ -f "$OUT/data-n0/seeds.json" ] ||
  "$B" demo record --out "$OUT/data-n0" --episodes 2000 --start over-target --expert-noise 0
train() { # run-dir [train flags...]
  local r=$1
  shift
  [ -d "$r/stage2/phase-a/checkpoints/last" ] ||
    "$B" train --curriculum "$HERE/external-crop.json" --stage all --dataset "$OUT/data-n0" \
      --boxes "$OUT/data-n0/boxes.jsonl" --checkpoint "$MODELS/pi0" --out "$r" --no-progress \
      --phase-steps stage2=49700 --save-every 5000 "$@"
}
ckpt() { echo "$1/stage2/phase-a/checkpoints/$2/pretrained_model"; }
# `evaluate` from the full task's start (anywhere on the table) on the report's seeds.
full() { # name checkpoint mode [eval flags...]
  local name=$1 checkpoint=$2 mode=$3
  shift 3
  "$B" eval sim --checkpoint "$checkpoint" --mode "$mode" --episodes 200 --no-filmstrips \
    --no-progress --out "$OUT/eval/$name" "$@" | grep '^| [A-Z]' | sed "s/^/$name /"
}
paired() { python3 "$HERE/paired.py" "$OUT/eval/$1" "$OUT/eval/$2"; }
R="$OUT/run-crop-plain-50k"
R1="$OUT/run-crop-plain-50k-seed1"
train "$R"
{
  evaluate committed-pi0 "$MODELS/pi0" pi0
  evaluate committed-pi0-mean4 "$MODELS/pi0" atvla
  for c in 010000 020000 030000 040000 045000 049700; do
    evaluate "plain50k-$c" "$(ckpt "$R" "$c")" external-crop
  done
  # The last checkpoint on seeds nobody chose, and from the full task's start.
  SEED_START=200000 evaluate plain50k-049700-s200000 "$(ckpt "$R" 049700)" external-crop
  SEED_START=200000 evaluate committed-pi0-mean4-s200000 "$MODELS/pi0" atvla
  full full-committed-pi0-mean4 "$MODELS/pi0" atvla
  full full-committed-oracle "$MODELS/external-crop" external-crop
  full plain50k-049700-anywhere "$(ckpt "$R" 049700)" external-crop
  python3 "$HERE/placement.py" "$OUT/eval/plain50k-"*
  paired plain50k-049700 committed-pi0-mean4
  paired plain50k-049700-s200000 committed-pi0-mean4-s200000
  paired plain50k-049700-anywhere full-committed-pi0-mean4
  paired plain50k-049700-anywhere full-committed-oracle
  python3 "$HERE/loss_blocks.py" "$R/stage2/phase-a/metrics.jsonl" 30000 50000 2000
} | tee "$OUT/paper-length.txt"
# The same model run as AtVLA on the full task (K = 4, its own rollout's crop): forced, gate
# closed, τ* calibrated on the full task's held-out episodes (the demo's split, every second
# frame), then τ* and a random gate at τ*'s closed-loop trigger rate.
[ -f "$OUT/data-full/seeds.json" ] ||
  "$B" demo record --out "$OUT/data-full" --episodes 2000 --seed-start 0
[ -f "$OUT/atvla50k-policy/embodiment.json" ] ||
  "$B" calibrate --checkpoint "$(ckpt "$R" 049700)" --dataset "$OUT/data-full" \
    --calibration-fraction 0.15 --split-seed 0 --stride 2 --out "$OUT/atvla50k-calibration" \
    --out-policy "$OUT/atvla50k-policy" --no-progress
{
  full atvla50k-forced "$(ckpt "$R" 049700)" atvla --force-refine
  full atvla50k-never "$(ckpt "$R" 049700)" atvla
  full atvla50k-tau "$OUT/atvla50k-policy" atvla
  rate=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["trigger_rate"])' \
    "$OUT/eval/atvla50k-tau/summary.json")
  full atvla50k-random "$OUT/atvla50k-policy" atvla --random-gate "$rate"
  paired atvla50k-tau atvla50k-random
  paired atvla50k-tau atvla50k-never
} | tee "$OUT/paper-length-atvla.txt"
# A second training seed (other batches, noise and times).
train "$R1" --seed 1
{
  for c in 020000 030000 035000 040000 045000 049700; do
    evaluate "plain50k-seed1-$c" "$(ckpt "$R1" "$c")" external-crop
  done
  full plain50k-seed1-049700-anywhere "$(ckpt "$R1" 049700)" external-crop
  python3 "$HERE/placement.py" "$OUT/eval/plain50k-seed1-"*
  paired plain50k-seed1-049700 committed-pi0-mean4
  paired plain50k-seed1-049700-anywhere full-committed-pi0-mean4
  python3 "$HERE/loss_blocks.py" "$R1/stage2/phase-a/metrics.jsonl" 30000 50000 2000
} | tee "$OUT/paper-length-seed1.txt"
