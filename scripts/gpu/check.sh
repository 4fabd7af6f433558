#!/usr/bin/env bash
# The one script to run when a GPU is lent: every GPU number the README may state comes from here.
#
#   scripts/gpu/check.sh --device cuda [--bin target-cuda/release/atvla] [--train-bin B] [--out DIR]
#   scripts/gpu/check.sh --device cpu            # dry run on this machine: small shapes, same steps
#
# Steps (each one's exit status is recorded; a failing step does not stop the others):
#  1. golden parity: `atvla infer` on every LeRobot fixture of crates/atvla/tests/fixtures/pi0
#     (the fixture's own inputs and noise) in f32 and bf16, max |Δ| of the final actions against
#     LeRobot 0.6.1's (which ran in f32); bounds f32 1e-4 (CPU reaches 7e-7) and bf16 5e-2 (8
#     mantissa bits through 10 Euler steps of a random model; CPU reaches 6e-3).
#  2. π0 latency at batch 1 (`atvla bench`): 1 and 2 views, 10 Euler steps, H 50 (the
#     `atvla` preset: π0 + 4 registers + crop MLP at the published size; `tiny-atvla` in a dry
#     run), bf16 weights; base π0 (one chunk), AtVLA with K = 4 and the gate closed, AtVLA
#     refining every step. Launches are eager (no CUDA graphs in candle 0.11).
#  3. one LoRA training step (`bench_train` example: rank 32 in SigLIP, Gemma and the expert, the
#     action head in full, recomputation on), batch 4, 1 view, bf16 base; peak device memory from
#     nvidia-smi sampled every 100 ms (peak host RSS on CPU).
#  4. LeRobot's PyTorch `sample_actions` on the same device and inputs, when `lerobot` imports
#     (scripts/bench/lerobot_pi0.py --device); otherwise recorded as not run.
# Writes OUT/gpu_check.json and OUT/gpu_check.md and prints the table.
#
# Without --bin/--train-bin it builds both (CPU: target/; CUDA: scripts/build-cuda.sh into
# target-cuda/). On a GPU machine without cargo, build them elsewhere and pass them; the CUDA
# libraries they link (cuBLAS, cuRAND, NVRTC) are found from $CUDA_LIB_DIRS, the PyPI toolkit of
# scripts/setup-cuda.sh (.cuda/lib), or the `nvidia-*` wheels of the machine's python3.
set -uo pipefail
cd "$(dirname "$0")/../.."
ROOT=$(pwd)
DEVICE=cuda
BIN=""
TRAIN_BIN=""
OUT=bench-out/gpu-check
RUNS=${RUNS:-5}
while [ $# -gt 0 ]; do
    case $1 in
        --device) DEVICE=$2; shift 2 ;;
        --bin) BIN=$2; shift 2 ;;
        --train-bin) TRAIN_BIN=$2; shift 2 ;;
        --out) OUT=$2; shift 2 ;;
        -h|--help) sed -n 2,27p "$0"; exit 0 ;;
        *) echo "unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
case $DEVICE in
    cpu) DRY=1 ;;
    cuda|cuda:*) DRY=0 ;;
    *) echo "--device must be cpu, cuda or cuda:N, got $DEVICE" >&2; exit 2 ;;
esac
mkdir -p "$OUT"
LOG=$OUT/steps.jsonl
: > "$LOG"
t_start=$(date +%s)

if [ -z "$BIN" ] || [ -z "$TRAIN_BIN" ]; then
    if [ "$DRY" = 1 ]; then
        cargo build --release -q -p atvla-cli && cargo build --release -q -p atvla-train --example bench_train || exit 1
        BIN=${BIN:-${CARGO_TARGET_DIR:-target}/release/atvla}
        TRAIN_BIN=${TRAIN_BIN:-${CARGO_TARGET_DIR:-target}/release/examples/bench_train}
    else
        scripts/build-cuda.sh || exit 1
        (source scripts/cuda-env.sh && CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$ROOT/target-cuda} \
            cargo build --release --locked -q -p atvla-train --example bench_train --features cuda) || exit 1
        BIN=${BIN:-target-cuda/release/atvla}
        TRAIN_BIN=${TRAIN_BIN:-target-cuda/release/examples/bench_train}
    fi
fi
if [ "$DRY" = 0 ]; then
    # The CUDA libraries the binaries link: the caller's, the PyPI toolkit of setup-cuda.sh, or
    # the machine's nvidia-* wheels.
    dirs=${CUDA_LIB_DIRS:-}
    [ -d "$ROOT/.cuda/lib" ] && dirs="$dirs:$ROOT/.cuda/lib"
    wheel_dirs=$(python3 - <<'PY' 2>/dev/null
import glob, os, site
roots = site.getsitepackages() + [site.getusersitepackages()]
print(":".join(sorted({os.path.dirname(p) for r in roots for p in glob.glob(os.path.join(r, "nvidia", "*", "lib", "*.so*"))})))
PY
)
    [ -n "$wheel_dirs" ] && dirs="$dirs:$wheel_dirs"
    export LD_LIBRARY_PATH="${dirs#:}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$OUT/gpu.txt" 2>&1
fi

# step NAME CMD...: runs CMD with stdout in OUT/NAME.out and stderr in OUT/NAME.log, and
# records its status and wall time.
step() {
    local name=$1; shift
    local t0; t0=$(date +%s.%N)
    "$@" > "$OUT/$name.out" 2> "$OUT/$name.log"
    local rc=$?
    local t1; t1=$(date +%s.%N)
    printf '{"step": "%s", "rc": %d, "wall_s": %s}\n' "$name" "$rc" \
        "$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.3f", b - a }')" >> "$LOG"
    [ $rc -eq 0 ] || echo "step $name failed (rc $rc): $OUT/$name.log" >&2
    return 0
}

echo "== 1. golden parity on $DEVICE"
for fx in crates/atvla/tests/fixtures/pi0/*/; do
    name=$(basename "$fx")
    for dt in f32 bf16; do
        step "parity_${name}_$dt" "$BIN" infer --checkpoint "$fx" --inputs "$fx/golden.safetensors" \
            --dtype "$dt" --device "$DEVICE" --out "$OUT/parity_${name}_$dt.safetensors" \
            --report "$OUT/parity_${name}_$dt.json"
    done
done

echo "== 2. latency at batch 1"
if [ "$DRY" = 1 ]; then PRESET=tiny-atvla; else PRESET=atvla; fi
for cams in 1 2; do
    step "latency_cam$cams" "$BIN" bench --preset "$PRESET" --cameras "$cams" --samples 4 \
        --runs "$RUNS" --dtype bf16 --device "$DEVICE" --report "$OUT/latency_cam$cams.json"
done

echo "== 3. one LoRA training step"
if [ "$DRY" = 1 ]; then TPRESET=tiny; else TPRESET=pi0; fi
if [ "$DRY" = 0 ] && command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 100 > "$OUT/train_mem.csv" 2>/dev/null &
    SMI=$!
fi
step train_step "$TRAIN_BIN" --preset "$TPRESET" --dtype bf16 --lora-rank 32 --recompute on \
    --batch 4 --cameras 1 --steps 2 --device "$DEVICE"
[ -n "${SMI:-}" ] && kill "$SMI" 2>/dev/null

echo "== 4. LeRobot on $DEVICE"
PY=${PY:-python3}
if "$PY" -c "import lerobot" 2> /dev/null; then
    tdev=${DEVICE/cuda:*/cuda}
    size=(); [ "$DRY" = 1 ] && size=(--tiny)
    step lerobot_make "$PY" scripts/bench/lerobot_pi0.py --make-checkpoint "$OUT/lerobot_ckpt" "${size[@]}"
    step lerobot_inputs "$PY" scripts/bench/lerobot_pi0.py --make-inputs "$OUT/lerobot_inputs.safetensors" "${size[@]}"
    step lerobot_latency "$PY" scripts/bench/lerobot_pi0.py --checkpoint "$OUT/lerobot_ckpt" \
        --inputs "$OUT/lerobot_inputs.safetensors" --repeat "$RUNS" --dtype bf16 --device "$tdev"
else
    printf '{"step": "lerobot_latency", "rc": -1, "wall_s": 0, "why": "lerobot does not import with %s"}\n' "$PY" >> "$LOG"
fi

python3 scripts/gpu/summarize.py "$OUT" "$DEVICE" "$(( $(date +%s) - t_start ))"
