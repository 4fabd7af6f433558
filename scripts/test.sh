#!/usr/bin/env bash
# The project's test command (README): Rust tests (the wire-decoder fuzz test among them, 10^5
# cases), then AtVLA's three training stages from a plain tiny random π0 on a lerobot-written
# dataset with a box sidecar, `atvla calibrate` and `atvla eval offline` on the result, then the
# real openpi client and the real LIBERO simulator against `atvla serve` running that export,
# with the gate firing on every step (--tau 0) so each reply goes through the whole refine path. Installs the Python
# environments it needs from PyPI and the system packages from Debian (scripts/setup-system.sh)
# on a fresh machine.
set -euo pipefail
cd "$(dirname "$0")/.."
TARGET=${CARGO_TARGET_DIR:-target}

echo "== system packages (OpenBLAS, ffmpeg) and oneMKL from PyPI"
scripts/setup-system.sh

echo "== third_party/candle-core is candle-core 0.11.1 plus its committed patch (third_party/README.md)"
scripts/check-third-party.sh

echo "== cargo test (workspace)"
cargo test --workspace --locked

echo "== the device-generic paths (what CUDA runs) forced on the CPU: golden parity, gradient parity with LeRobot (with and without recomputation), the policy"
# --workspace, not -p atvla: the same feature set as the run above, so nothing is rebuilt (-p
# resolves the dependencies' features alone and rebuilt them, ~3 min on 2 cores).
ATVLA_GENERIC_PATHS=1 cargo test --workspace --locked --test golden_lerobot --test train_grad_parity --test policy
ATVLA_GENERIC_PATHS=1 cargo test --workspace --locked --lib nn::paths

echo "== build atvla and the stub server"
cargo build --workspace --locked --bins --example stub_server
TOK=crates/atvla/tests/fixtures/tokenizer/tokenizer.json
DATA=crates/atvla-dataset/tests/fixtures/v30_images
BOXES=crates/atvla-train/tests/fixtures/v30_images.boxes.jsonl
# A plain tiny π0 (no registers, crop MLP or box head; horizon 10, LIBERO executes 5 per query).
PI0=$TARGET/test-sh/tiny-pi0
rm -rf "$PI0" "$TARGET/test-sh/tiny-cfg"
"$TARGET/debug/atvla" dev init-random --preset tiny-atvla --seed 0 --out "$TARGET/test-sh/tiny-cfg"
python3 - "$TARGET/test-sh/tiny-cfg/atvla.json" "$TARGET/test-sh/tiny-pi0.json" <<'PY'
import json, sys
c = json.load(open(sys.argv[1]))
c["vision"]["num_registers"] = 0
c.pop("crop_pos_hidden", None)
json.dump(c, open(sys.argv[2], "w"))
PY
"$TARGET/debug/atvla" dev init-random --config "$TARGET/test-sh/tiny-pi0.json" --seed 0 --out "$PI0"
echo "== atvla train --curriculum atvla-tiny --stage all: the three stages from the plain π0 on a lerobot-written LIBERO-keyed dataset with a box sidecar; the export is what gets served"
RUN=$TARGET/test-sh/train
rm -rf "$RUN"
"$TARGET/debug/atvla" train --curriculum atvla-tiny --stage all --no-progress --boxes "$BOXES" \
    --dataset "$DATA" --checkpoint "$PI0" --tokenizer "$TOK" --out "$RUN"
CKPT=$RUN/stage2/phase-a/checkpoints/last/pretrained_model
echo "== atvla calibrate and eval offline on the export (episode 1, every second frame): the export describes itself (embodiment.json, policy.json), calibrate records τ* in it"
# atvla-tiny trains on every episode of the small fixture, so scoring one needs the explicit flag.
"$TARGET/debug/atvla" calibrate --checkpoint "$CKPT" --dataset "$DATA" --allow-training-episodes \
    --episodes 1 --stride 2 --no-progress --out "$TARGET/test-sh/calibrate"
"$TARGET/debug/atvla" eval offline --checkpoint "$CKPT" --dataset "$DATA" --allow-training-episodes \
    --episodes 1 --stride 2 --no-progress --out "$TARGET/test-sh/eval-offline"
# The directory is the whole command; --tau 0 overrides its τ* so every reply refines.
SERVE="$TARGET/debug/atvla serve --checkpoint $CKPT --tau 0 --port {port}"
export ATVLA_TEST_CHECKPOINT=$CKPT
export ATVLA_SERVER_CMD=$SERVE
export ATVLA_SLOW_SERVER_CMD="$SERVE --debug-delay-ms {sleep_ms}"
export ATVLA_EXPECT_REFINED=1

echo "== scripts/gpu/check.sh --device cpu: the GPU check's dry run (parity, latency, a training step, its table)"
cargo build --workspace --locked -q --example bench_train
scripts/gpu/check.sh --device cpu --bin "$TARGET/debug/atvla" \
    --train-bin "$TARGET/debug/examples/bench_train" --out "$TARGET/test-sh/gpu-check"

echo "== bench_train --stage2: the AtVLA stage-2 step (2 views, rollout crops, L_ag, L_cp) in 2 row shards"
"$TARGET/debug/examples/bench_train" --preset tiny-atvla --stage2 --cameras 2 --batch 2 --shards 2 \
    --steps 2 --dtype f32 > "$TARGET/test-sh/stage2.json"
python3 - "$TARGET/test-sh/stage2.json" <<'PY'
import json, math, sys
d = json.load(open(sys.argv[1]))
s = d["stage2"]
assert s["crops"] == "Rollout" and len(s["locate_s"]) == 2 and min(s["locate_s"]) > 0, s
assert all(math.isfinite(x) for x in d["losses"]) and min(s["train_s"]) > 0, d
print(f"stage 2: locate {s['locate_s']} s, step {s['train_s']} s, losses {d['losses']}")
PY

echo "== real openpi-client against atvla serve (tiny random AtVLA, gate firing every step)"
tests/python/run.sh

echo "== real LIBERO simulator against atvla serve: one libero_spatial episode at the native 256², 3 replanning steps"
scripts/libero/run.sh --out "$TARGET/libero-smoke" -- --suite libero_spatial --tasks 0 --episodes 1 \
    --max-replans 3 --resolution 256 --strict --expect-refined
echo "test.sh: all passed"
