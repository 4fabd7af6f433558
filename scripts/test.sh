#!/usr/bin/env bash
# The project's test command (README): Rust tests (the wire-decoder fuzz test among them, 10^5
# cases), then a few `atvla train` steps of a tiny random AtVLA policy (register tokens +
# crop-position MLP) on a lerobot-written dataset, then the real openpi client and the real LIBERO
# simulator against `atvla serve` running that training run's export, with the gate firing on
# every step (--tau 0) so each reply goes through the whole refine path. Installs the Python
# environments it needs from PyPI and the system packages from Debian (scripts/setup-system.sh)
# on a fresh machine.
set -euo pipefail
cd "$(dirname "$0")/.."
TARGET=${CARGO_TARGET_DIR:-target}

echo "== system packages (OpenBLAS, ffmpeg) and oneMKL from PyPI"
scripts/setup-system.sh

echo "== cargo test (workspace)"
cargo test --workspace --locked

echo "== build atvla and the stub server"
cargo build --locked -p atvla-cli
cargo build --locked -p atvla-serve --example stub_server
CKPT=$TARGET/test-sh/tiny-atvla
rm -rf "$CKPT"
"$TARGET/debug/atvla" init-random --preset tiny-atvla --seed 0 --out "$CKPT"
TOK=crates/atvla/tests/fixtures/tokenizer/tokenizer.json
echo "== atvla train: a few LoRA steps of the tiny AtVLA on a lerobot-written LIBERO-keyed dataset; the export is what gets served"
RUN=$TARGET/test-sh/train
rm -rf "$RUN"
"$TARGET/debug/atvla" train --config crates/atvla-train/presets/smoke-tiny.json --no-progress \
    --dataset crates/atvla-dataset/tests/fixtures/v30_images --checkpoint "$CKPT" --tokenizer "$TOK" --out "$RUN"
CKPT=$RUN/checkpoints/last/pretrained_model
SERVE="$TARGET/debug/atvla serve --checkpoint $CKPT --tokenizer $TOK --embodiment libero --mode atvla --samples 4 --tau 0 --device cpu --port {port}"
export ATVLA_TEST_CHECKPOINT=$CKPT
export ATVLA_SERVER_CMD=$SERVE
export ATVLA_SLOW_SERVER_CMD="$SERVE --debug-delay-ms {sleep_ms}"
export ATVLA_EXPECT_REFINED=1

echo "== real openpi-client against atvla serve (tiny random AtVLA, gate firing every step)"
tests/python/run.sh

echo "== real LIBERO simulator against atvla serve: one libero_spatial episode at the native 256², 3 replanning steps"
scripts/libero/run.sh --out "$TARGET/libero-smoke" -- --suite libero_spatial --tasks 0 --episodes 1 \
    --max-replans 3 --resolution 256 --strict --expect-refined
echo "test.sh: all passed"
