#!/usr/bin/env bash
# The tower measurement of docs/demo.md ("A wider tower, or finer patches"): does the crop branch
# read the button when the vision tower is wider, or its patches finer? For each tower
# (`tower-<name>.json`: the demo's `Pi0Config::demo` with the vision tower 4× wider, or with
# 14-px patches, SigLIP So400m/14's), a π0 from scratch exactly as `atvla demo train` makes
# the committed one (the same 2 000 demonstrations, seed 0 init, `pretrain.json` = the
# `configs/pretrain.json` it writes), then the oracle-crop curriculum of crop_grounding.sh's
# control (`external-crop.json`, stage 2 cut to 5 700: 6 000 crop updates) on the σ = 0
# over-target demonstrations, each evaluated from the over-target start on seeds
# 100 000–100 199 beside its own π0 (one sample and the mean of 4) and the report's probes of
# that π0's tokens; for the towers in GROUNDED
# the same with λ_ag^c = 1 (crop_grounding.sh's `external-crop-ground.json`, cut alike).
# TOWERS="demo wide p14" chooses (demo: the committed shape, from scratch: the paired control).
# Not a test: about 3 h on 2 cores (π0 from scratch 11 min for the committed shape and the wider
# tower, about 30 for 14-px patches; 15–30 min per crop run; a minute per evaluation; measured
# with another run beside them). Finished pieces are skipped, so a rerun continues.
#
#   scripts/demo/over-target/tower.sh     # OUT=runs/over-target
set -euo pipefail
cd "$(dirname "$0")/../../.."
. scripts/demo/over-target/env.sh
TOWERS=${TOWERS:-demo wide p14}
GROUNDED=${GROUNDED:-p14}
[ -f "$OUT/data-full/seeds.json" ] ||
  "$B" demo record --out "$OUT/data-full" --episodes 2000 --seed-start 0
[ -f "$OUT/data-n0/seeds.json" ] ||
  "$B" demo record --out "$OUT/data-n0" --episodes 2000 --start over-target --expert-noise 0
for t in $TOWERS; do
  R="$OUT/tower-$t"
  if [ ! -f "$R/base/model.safetensors" ]; then
    if [ "$t" = demo ]; then
      "$B" dev init-random --preset demo --out "$R/base" --seed 0 --init train
    else
      "$B" dev init-random --config "$HERE/tower-$t.json" --out "$R/base" --seed 0 --init train
    fi
    cp crates/atvla-sim/assets/tokenizer.json "$R/base/"
  fi
  [ -d "$R/pretrain/checkpoints/005000" ] ||
    "$B" train --config "$HERE/pretrain.json" --dataset "$OUT/data-full" --checkpoint "$R/base" \
      --out "$R/pretrain" --no-progress
  PI0="$R/pretrain/checkpoints/005000/pretrained_model"
  # The report's probes of this π0's tokens (its tower is frozen, so they are the initialised
  # tower's): `atvla demo probe` reads a models directory, here the committed manifest with the
  # model and its one `pi0` entry replaced.
  mkdir -p "$R/probe-models"
  ln -sfn "$(realpath "$PI0")" "$R/probe-models/pi0"
  python3 - "$MODELS/manifest.json" "$PI0/atvla.json" "$R/probe-models/manifest.json" <<'PY'
import json, sys
m = json.load(open(sys.argv[1]))
m["model"] = json.load(open(sys.argv[2]))
m["models"] = [{"variant": "pi0", "dir": "pi0", "curriculum_steps": 0, "tau": None}]
json.dump(m, open(sys.argv[3], "w"), indent=1)
PY
  [ -f "$R/probe.txt" ] || "$B" demo probe --models "$R/probe-models" --frames 300 > "$R/probe.txt"
  [ -d "$R/crop/stage2/phase-a/checkpoints/last" ] ||
    "$B" train --curriculum "$HERE/external-crop.json" --stage all --dataset "$OUT/data-n0" \
      --boxes "$OUT/data-n0/boxes.jsonl" --checkpoint "$PI0" --out "$R/crop" --no-progress \
      --phase-steps stage2=5700 --save-every 1000
  grounded=
  case " $GROUNDED " in *" $t "*) grounded=1 ;; esac
  [ -z "$grounded" ] || [ -d "$R/crop-ground/stage2/phase-a/checkpoints/last" ] ||
    "$B" train --curriculum "$HERE/external-crop-ground.json" --stage all \
      --dataset "$OUT/data-n0" --boxes "$OUT/data-n0/boxes.jsonl" --checkpoint "$PI0" \
      --out "$R/crop-ground" --no-progress --phase-steps stage2=5700 --save-every 1000
  {
    evaluate "$t-pi0" "$PI0" pi0
    evaluate "$t-pi0-mean4" "$PI0" atvla
    for c in 003000 005700; do
      evaluate "$t-crop-$c" "$R/crop/stage2/phase-a/checkpoints/$c/pretrained_model" external-crop
      [ -z "$grounded" ] || evaluate "$t-crop-ground-$c" \
        "$R/crop-ground/stage2/phase-a/checkpoints/$c/pretrained_model" external-crop
    done
    python3 "$HERE/placement.py" "$OUT/eval/$t-"*
    grep '^| pi0' "$R/probe.txt"
  } | tee "$OUT/tower-$t.txt"
done
