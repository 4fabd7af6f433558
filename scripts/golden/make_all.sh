#!/usr/bin/env bash
# Regenerate every committed golden fixture (LeRobot 0.6.1, CPU, f32, 2 threads).
# Usage: scripts/golden/make_all.sh            (uses .venv-golden/bin/python unless $PYTHON is set)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
PY="${PYTHON:-$ROOT/.venv-golden/bin/python}"
GEN="$ROOT/scripts/golden/gen_pi0_fixtures.py"
FIX="$ROOT/crates/atvla/tests/fixtures"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=2 PYTHONHASHSEED=0

# tiny sizes shared by cam1_h4 / cam3_h50
TINY=(--vision-width 32 --vision-layers 2 --vision-heads 2 --vision-mlp 64
      --llm-width 64 --llm-mlp 128 --expert-width 32 --expert-mlp 64
      --layers 2 --head-dim 8 --heads 8 --kv-heads 1 --vocab 512
      --batch 2 --tokens 8 --state-dim 32 --action-dim 32 --steps 10)

rm -rf "$FIX/pi0/cam1_h4" "$FIX/pi0/cam3_h50" "$FIX/pi0/cam2_h10_wide" "$FIX/tokenizer" "$FIX/grads"

"$PY" "$GEN" --out "$FIX/pi0/cam1_h4" --seed 1 "${TINY[@]}" \
    --cameras 1 --masked-camera none --chunk 4 --image-size 224 \
    --preprocess-sizes 256x256,240x320

"$PY" "$GEN" --out "$FIX/pi0/cam3_h50" --seed 2 "${TINY[@]}" \
    --cameras 3 --masked-camera 2 --chunk 50 --image-size 224 --no-preprocess --no-vision-layers

"$PY" "$GEN" --out "$FIX/pi0/cam2_h10_wide" --seed 3 \
    --vision-width 48 --vision-layers 2 --vision-heads 3 --vision-mlp 96 \
    --llm-width 96 --llm-mlp 192 --expert-width 48 --expert-mlp 96 \
    --layers 3 --head-dim 16 --heads 8 --kv-heads 1 --vocab 512 \
    --batch 2 --tokens 12 --state-dim 32 --action-dim 32 --steps 10 \
    --cameras 2 --masked-camera 0 --chunk 10 --image-size 112 --published-layout \
    --preprocess-sizes 128x128,300x200,90x160

# gradients of LeRobot's loss.backward() on two of the models above (real action dim < 32)
GRADS="$ROOT/scripts/golden/gen_pi0_grads.py"
"$PY" "$GRADS" --fixture "$FIX/pi0/cam1_h4" --out "$FIX/grads/cam1_h4" --seed 1 --action-dim 7
"$PY" "$GRADS" --fixture "$FIX/pi0/cam2_h10_wide" --out "$FIX/grads/cam2_h10_wide" --seed 2 --action-dim 14 \
    --expert-layer 2 --gemma-layer 1 --siglip-layer 1

"$PY" "$ROOT/scripts/golden/gen_tokenizer_fixture.py" --out "$FIX/tokenizer" --vocab 512 --max-length 48

du -sh "$FIX"/pi0/* "$FIX"/grads/* "$FIX"/tokenizer
