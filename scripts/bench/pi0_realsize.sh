#!/usr/bin/env bash
# Real-size π0 (≈3.3 B parameters, random weights, LeRobot layout) on this CPU, side by side in one
# run: LeRobot 0.6.1's PyTorch `sample_actions` and ours, 1 camera, 10 Euler steps, horizon 50,
# the same inputs and noise, the same thread count. Prints both times, their ratio, peak memory,
# and how far the two implementations' actions are apart, then a per-phase table and which GEMM
# path atvla ran (`nn::gemm`: MKL AMX bf16 / MKL sgemm / candle fallback). Not a test: it needs
# ~16 GB of disk, ~22 GB of RAM at its peak (one process at a time) and several minutes.
#
#   scripts/bench/pi0_realsize.sh            # f32 and bf16, 2 threads, 3 runs each
#   THREADS=2 REPEAT=3 DTYPES="f32" scripts/bench/pi0_realsize.sh
#   CKPT=/shared/pi0-random PY=/path/to/lerobot-venv/bin/python scripts/bench/pi0_realsize.sh
#
# Per-GEMM throughput on the same shapes: `cargo run --release -p atvla --example gemm`.
set -euo pipefail
cd "$(dirname "$0")/../.."
THREADS=${THREADS:-2}
REPEAT=${REPEAT:-3}
DTYPES=${DTYPES:-"f32 bf16"}
CKPT=${CKPT:-scratch/pi0-random}
INPUTS=${INPUTS:-scratch/bench_inputs.safetensors}
OUT=${OUT:-bench-out/pi0_realsize}
PY=${PY:-.venv-golden/bin/python}
mkdir -p "$OUT" scratch

if [ ! -x "$PY" ]; then
  echo "needs the golden venv (Python >= 3.12 + lerobot[pi]==0.6.1): see scripts/golden/README.md" >&2
  exit 1
fi
cargo build --release -q -p atvla-cli
BIN=${CARGO_TARGET_DIR:-target}/release/atvla
echo "load: $(uptime)"
# `.done` marks a complete checkpoint (a shared directory may be half-written by a killed run).
if [ ! -f "$CKPT/.done" ]; then
  $BIN dev init-random --preset pi0 --out "$CKPT" --layout lerobot
  touch "$CKPT/.done"
fi
[ -f "$INPUTS" ] || $PY scripts/bench/lerobot_pi0.py --make-inputs "$INPUTS" > /dev/null

for dt in $DTYPES; do
  echo "== LeRobot $dt"
  $PY scripts/bench/lerobot_pi0.py --checkpoint "$CKPT" --inputs "$INPUTS" --threads "$THREADS" \
      --repeat "$REPEAT" --dtype "$dt" --out-actions "$OUT/lerobot_actions_$dt.safetensors" \
      > "$OUT/lerobot_$dt.json" 2> "$OUT/lerobot_$dt.log"
  echo "== atvla $dt"
  $BIN --threads "$THREADS" infer --checkpoint "$CKPT" --inputs "$INPUTS" --repeat "$REPEAT" \
      --dtype "$dt" --report "$OUT/atvla_$dt.json" --out "$OUT/atvla_actions_$dt.safetensors" \
      > "$OUT/atvla_$dt.log" 2>&1
done
echo "load: $(uptime)"
$PY scripts/bench/compare_realsize.py "$OUT" $DTYPES
