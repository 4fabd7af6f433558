#!/usr/bin/env bash
# The over-target diagnostic of docs/demo.md ("The precision part alone: does any policy here
# follow the button?"): demonstrations that start just above the red plate, with the expert's
# noise and without; the committed π0 post-trained by atvla-demo's `pi0` and `external-crop`
# curricula (stage 0 dropped; pi0.json / external-crop.json here, 300 + 9 700 updates); every
# model evaluated from the same kind of start on seeds 100 000–100 199; the paired training
# loss; then the controls: every parameter trained at the base's rate (full-*.json), and the
# answer handed over as state numbers (privileged.json, tabletop-privileged.json,
# privileged_stats.py) or by the crop's position (--box-on button, --crop button). Not a test:
# about 3 h 20 min on 2 cores (the sum of the pieces as they ran: 3–5 min per recording, 4–6 min
# per 3 000-update run, 10–13 min per 5 000-update full run, 13–20 min per 10 000-update run,
# 8 min of evaluation). Finished pieces are skipped, so a rerun continues.
#
#   scripts/demo/over-target/run.sh                 # OUT=runs/over-target, MODELS=demo/models
set -euo pipefail
cd "$(dirname "$0")/../../.."
. scripts/demo/over-target/env.sh

record() { # name noise [record flags...]
  local name=$1 noise=$2
  shift 2
  [ -f "$OUT/data-$name/seeds.json" ] ||
    "$B" demo record --out "$OUT/data-$name" --episodes 2000 --start over-target \
      --expert-noise "$noise" "$@"
}
train() { # name data variant [train flags...]
  local name=$1 data=$2 variant=$3
  shift 3
  [ -d "$OUT/run-$name/stage2/phase-a/checkpoints/last" ] ||
    "$B" train --curriculum "$HERE/$variant.json" --stage all --dataset "$OUT/data-$data" \
      --boxes "$OUT/data-$data/boxes.jsonl" --checkpoint "$MODELS/pi0" --out "$OUT/run-$name" \
      --no-progress "$@"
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
# Every parameter but the tower's (its last block too), the base's rate (1e-3, cosine), 5 000.
train full-pi0 n0 full-pi0
train full-crop n0 full-external-crop
# The answer handed over: as two state numbers (the button's offset, an embodiment of 6 state
# dims, the base's statistics for the other dims) or by where the crop is (centred on the button).
record n0-priv 0 --privileged-state
record n0-bb 0 --box-on button
[ -f "$OUT/norm-priv.json" ] || {
  "$B" dataset stats --format openpi --horizon 10 "$OUT/data-n0-priv" >"$OUT/stats-priv.json"
  python3 "$HERE/privileged_stats.py" "$MODELS/pi0/norm_stats.json" "$OUT/stats-priv.json" \
    "$OUT/norm-priv.json"
}
train n0L-priv n0-priv privileged --norm-stats "$OUT/norm-priv.json"
train n0L-priv-own n0-priv privileged --norm-stats "$OUT/stats-priv.json" # the data's own stats
train n0L-priv-seed1 n0-priv privileged --norm-stats "$OUT/norm-priv.json" --seed 1 --save-every 100000
train n0L-bb n0-bb external-crop
train n0L-bb-seed1 n0-bb external-crop --seed 1 --save-every 100000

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
  evaluate full-pi0 "$(ckpt full-pi0 last)" pi0
  evaluate full-oracle "$(ckpt full-crop last)" external-crop
  for c in 003000 006000 009700; do
    evaluate "n0L-priv-$c" "$(ckpt n0L-priv "$c")" pi0 --privileged-state
  done
  evaluate n0L-priv-mean4 "$(ckpt n0L-priv last)" atvla --privileged-state
  evaluate n0L-priv-mean16 "$(ckpt n0L-priv last)" atvla --privileged-state --samples 16
  evaluate n0L-priv-h1 "$(ckpt n0L-priv last)" pi0 --privileged-state --executed 1
  evaluate n0L-priv-own "$(ckpt n0L-priv-own last)" pi0 --privileged-state
  evaluate n0L-priv-seed1 "$(ckpt n0L-priv-seed1 last)" pi0 --privileged-state
  evaluate n0L-priv-seed1-mean4 "$(ckpt n0L-priv-seed1 last)" atvla --privileged-state
  evaluate n0L-button-crop "$(ckpt n0L-bb last)" external-crop --crop button
  evaluate n0L-button-crop-seed1 "$(ckpt n0L-bb-seed1 last)" external-crop --crop button
  # The demonstrations' own scenes and starts.
  SEED_START=0 evaluate train-seeds-pi0 "$(ckpt n0L-pi0 last)" pi0
  SEED_START=0 evaluate train-seeds-crop "$(ckpt n0L-crop last)" external-crop
  SEED_START=0 evaluate train-seeds-full-pi0 "$(ckpt full-pi0 last)" pi0
  SEED_START=0 evaluate train-seeds-full-crop "$(ckpt full-crop last)" external-crop
  SEED_START=0 evaluate train-seeds-priv "$(ckpt n0L-priv last)" pi0 --privileged-state
  SEED_START=0 evaluate train-seeds-button-crop "$(ckpt n0L-bb last)" external-crop --crop button
  echo "paired training loss, oracle crop (A) against π0 (B), stage 2 of the 10 000-update runs:"
  python3 "$HERE/paired_loss.py" "$OUT/run-n0L-crop/stage2/phase-a/metrics.jsonl" \
    "$OUT/run-n0L-pi0/stage2/phase-a/metrics.jsonl"
  for a in full-crop:full-pi0 n0L-priv:n0L-pi0 n0L-bb:n0L-pi0; do
    echo "paired training loss, ${a%%:*} (A) against ${a##*:} (B):"
    python3 "$HERE/paired_loss.py" "$OUT/run-${a%%:*}/stage2/phase-a/metrics.jsonl" \
      "$OUT/run-${a##*:}/stage2/phase-a/metrics.jsonl"
  done
  echo "placement of the press (episodes that reached the plate): miss from the button"
  python3 "$HERE/placement.py" "$OUT"/eval/{n0L-pi0-009700,n0L-pi0-mean4,n0L-priv-009700} \
    "$OUT"/eval/{n0L-priv-mean4,n0L-priv-mean16,n0L-priv-seed1,n0L-priv-seed1-mean4}
} | tee "$OUT/table.txt"
