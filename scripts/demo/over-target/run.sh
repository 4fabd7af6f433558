#!/usr/bin/env bash
# The over-target diagnostic of docs/demo.md ("The precision part alone: does any policy here
# follow the button?"): demonstrations that start just above the red plate, with the expert's
# noise and without; the committed π0 post-trained by atvla-demo's `pi0` and `external-crop`
# curricula (stage 0 dropped; pi0.json / external-crop.json here, 300 + 9 700 updates); every
# model evaluated from the same kind of start on seeds 100 000–100 199; the paired training
# loss. Not a test: about 1 h 30 min on 2 cores (the sum of the pieces as they ran: 3–5 min per
# recording, 4–6 min per 3 000-update run, 13–20 min per
# 10 000-update run, 4 min of evaluation). Finished pieces are skipped, so a rerun continues.
#
#   scripts/demo/over-target/run.sh                 # OUT=runs/over-target, MODELS=demo/models
set -euo pipefail
cd "$(dirname "$0")/../../.."
HERE=scripts/demo/over-target
OUT=${OUT:-runs/over-target}
MODELS=${MODELS:-demo/models}
cargo build --release -q -p atvla-cli
B=${CARGO_TARGET_DIR:-target}/release/atvla
mkdir -p "$OUT"

record() { # name noise
  [ -f "$OUT/data-$1/seeds.json" ] ||
    "$B" demo record --out "$OUT/data-$1" --episodes 2000 --start over-target --expert-noise "$2"
}
train() { # name data variant [train flags...]
  local name=$1 data=$2 variant=$3
  shift 3
  [ -d "$OUT/run-$name/stage2/phase-a/checkpoints/last" ] ||
    "$B" train --curriculum "$HERE/$variant.json" --stage all --dataset "$OUT/data-$data" \
      --boxes "$OUT/data-$data/boxes.jsonl" --checkpoint "$MODELS/pi0" --out "$OUT/run-$name" \
      --no-progress "$@"
}
evaluate() { # name checkpoint mode
  "$B" eval sim --checkpoint "$2" --mode "$3" --start over-target --episodes 200 \
    --seed-start 100000 --no-filmstrips --no-progress --out "$OUT/eval/$1" | grep '^| [A-Z]' |
    sed "s/^/$1 /"
}
ckpt() { echo "$OUT/run-$1/stage2/phase-a/checkpoints/$2/pretrained_model"; }

record n05 0.05
record n0 0
train n05-pi0 n05 pi0 --phase-steps stage2=2700
train n05-crop n05 external-crop --phase-steps stage2=2700
train n0-pi0 n0 pi0 --phase-steps stage2=2700
train n0-crop n0 external-crop --phase-steps stage2=2700
train n0L-pi0 n0 pi0
train n0L-crop n0 external-crop
train n0L-crop-seed1 n0 external-crop --seed 1 --save-every 100000

{
  evaluate committed-pi0 "$MODELS/pi0" pi0
  evaluate committed-pi0-mean4 "$MODELS/pi0" atvla
  evaluate committed-oracle "$MODELS/external-crop" external-crop
  for n in n05 n0; do
    evaluate "$n-pi0-3000" "$(ckpt "$n-pi0" last)" pi0
    evaluate "$n-oracle-3000" "$(ckpt "$n-crop" last)" external-crop
  done
  for c in 001000 003000 005000 007000 009700; do
    evaluate "n0L-pi0-$c" "$(ckpt n0L-pi0 "$c")" pi0
    evaluate "n0L-oracle-$c" "$(ckpt n0L-crop "$c")" external-crop
  done
  evaluate n0L-pi0-mean4 "$(ckpt n0L-pi0 last)" atvla
  evaluate n0L-oracle-seed1 "$(ckpt n0L-crop-seed1 last)" external-crop
  # The demonstrations' own scenes and starts.
  for v in pi0:pi0 crop:external-crop; do
    "$B" eval sim --checkpoint "$(ckpt "n0L-${v%%:*}" last)" --mode "${v##*:}" --start over-target \
      --episodes 200 --seed-start 0 --no-filmstrips --no-progress --out "$OUT/eval/train-seeds-${v%%:*}" |
      grep '^| [A-Z]' | sed "s/^/train-seeds-${v%%:*} /"
  done
  echo "paired training loss, oracle crop (A) against π0 (B), stage 2 of the 10 000-update runs:"
  python3 "$HERE/paired_loss.py" "$OUT/run-n0L-crop/stage2/phase-a/metrics.jsonl" \
    "$OUT/run-n0L-pi0/stage2/phase-a/metrics.jsonl"
} | tee "$OUT/table.txt"
