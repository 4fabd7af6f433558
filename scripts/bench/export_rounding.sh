#!/usr/bin/env bash
# What a bf16 export would round away of a LoRA fine-tune over a bf16 base, the reason exports
# keep trained tensors in f32 (README, "Output"): a tiny random π0 in bf16, `atvla train` with
# LoRA r 16 in all three towers + the action head at a constant rate, then
# export_rounding.py on the base and the export.
#
#   LR=5e-5 STEPS=200 BIN=target/release/atvla scripts/bench/export_rounding.sh
#
# Needs a built atvla (BIN, default target/debug/atvla) and a Python with numpy (PY, default the
# serve-tests venv scripts/test.sh installs). About 4 min in a debug build on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${BIN:-target/debug/atvla}
PY=${PY:-.venv-serve-tests/bin/python}
LR=${LR:-5e-5}
STEPS=${STEPS:-200}
W=${W:-scratch/export-rounding}
rm -rf "$W"
mkdir -p "$W"
"$BIN" dev init-random --preset tiny --dtype bf16 --out "$W/base" > "$W/init.log" 2>&1
cat > "$W/train.json" <<J
{
  "steps": $STEPS, "batch_size": 2, "accumulation": 1, "seed": 0, "base_dtype": "checkpoint",
  "recompute": true, "save_every": $STEPS, "log_every": 10,
  "trainable": {"registers": false, "action_head": true, "crop_pos_mlp": false,
    "lora": {"rank": 16, "alpha": 16, "siglip": true, "gemma": true, "expert": true}},
  "optimizer": {"betas": [0.9, 0.95], "eps": 1e-8, "weight_decay": 1e-10, "max_grad_norm": 1.0},
  "schedule": {"kind": "constant", "lr": $LR},
  "data": {"embodiment": "libero", "workers": 1, "queue": 2}
}
J
"$BIN" --threads 2 train --config "$W/train.json" \
  --dataset crates/atvla-dataset/tests/fixtures/v30_images --checkpoint "$W/base" --out "$W/run" \
  --tokenizer crates/atvla/tests/fixtures/tokenizer/tokenizer.json --no-progress > "$W/train.log" 2>&1 \
  || { tail -20 "$W/train.log" >&2; exit 1; }
"$PY" scripts/bench/export_rounding.py "$W/base/model.safetensors" \
  "$W/run/checkpoints/last/pretrained_model/model.safetensors"
