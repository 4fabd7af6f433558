#!/usr/bin/env bash
# Builds `atvla` with candle's CUDA backend (`--device cuda[:N]`) on any Linux x86_64 machine, GPU
# or not: the toolkit comes from PyPI (scripts/setup-cuda.sh, a no-op once installed) and the
# kernels are compiled for $CUDA_COMPUTE_CAP (default 90: H100 / H200; see scripts/cuda-env.sh).
#   scripts/build-cuda.sh [CARGO_ARGS...]          cargo build --release -p atvla-cli --features cuda
#   scripts/build-cuda.sh --clippy [CARGO_ARGS...] the same crates under clippy, -D warnings
# Output: $CARGO_TARGET_DIR (default target-cuda/, so that it does not rebuild target/'s CPU
# build)/release/atvla. To run it on a GPU machine: `source scripts/cuda-env.sh` first (the CUDA
# libraries are in .cuda/lib); it needs an NVIDIA driver that supports CUDA 13.4 (r580 or newer).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
mode=build
if [ "${1:-}" = "--clippy" ]; then
  mode=clippy
  shift
fi
scripts/setup-cuda.sh >/dev/null
# shellcheck source=scripts/cuda-env.sh
source scripts/cuda-env.sh
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/target-cuda}"
echo "build-cuda.sh: $mode, sm_$CUDA_COMPUTE_CAP, nvcc $NVCC, target dir $CARGO_TARGET_DIR"
case "$mode" in
  build) cargo build --release --locked -p atvla-cli --features cuda "$@" ;;
  clippy) cargo clippy --release --locked -p atvla-cli --features cuda --all-targets "$@" -- -D warnings ;;
esac
