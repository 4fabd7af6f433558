#!/usr/bin/env bash
# Real-size π0 training step on this CPU (≈3.3 B parameters, random weights), side by side, one
# process at a time: ours (crates/atvla-train/examples/bench_train/: frozen base, LoRA rank 32 in
# SigLIP, Gemma and the expert, the action head in full, per-layer recomputation) and LeRobot
# 0.6.1's PyTorch step (scripts/bench/lerobot_train_step.py: the same trainable set through PEFT,
# gradient checkpointing). Same batch size, cameras, thread count and frozen dtype. Peak memory
# from /usr/bin/time -v (max RSS) and each process's own report. Not a test: each side needs
# ~10-20 GB of RAM and minutes per step on 2 cores.
#
#   scripts/bench/train_realsize.sh                       # batch 4, 1 camera, bf16 base, 5 steps
#   BATCH=4 STEPS=2 DTYPE=bf16 LOCK=target/bench.lock scripts/bench/train_realsize.sh
#   SIDES="atvla" scripts/bench/train_realsize.sh         # one side only
#   SIDES="atvla-stage2" STEPS=3 scripts/bench/train_realsize.sh
#
# Sides: `atvla` and `lerobot` (π0 LoRA, the same trainable set), `atvla-stage2` (AtVLA's stage-2
# step: preset `atvla`, 2 views and a crop segment, L_ag and L_cp on, the paper's stage-2
# trainable set; CROPS=rollout (default: every row's crop from the deployed locate stage on the
# current weights, timed apart) or ground-truth; LeRobot has no such step).
#
# LOCK: a file to `flock` around each run (a shared machine where one big process runs at a
# time). LR_MODE: lora (needs `peft`, lerobot[peft]), expert-only or full.
set -euo pipefail
cd "$(dirname "$0")/../.."
THREADS=${THREADS:-2}
BATCH=${BATCH:-4}
CAMERAS=${CAMERAS:-1}
# 5: RSS after each step is in atvla.json, and its growth after step 2 must be ~0.
STEPS=${STEPS:-5}
DTYPE=${DTYPE:-bf16}
RANK=${RANK:-32}
RECOMPUTE=${RECOMPUTE:-on}
LR_MODE=${LR_MODE:-lora}
SIDES=${SIDES:-"atvla lerobot"}
CROPS=${CROPS:-rollout}
PY=${PY:-.venv-golden/bin/python}
OUT=${OUT:-bench-out/train_realsize}
LOCK=${LOCK:-}
mkdir -p "$OUT"

locked() { if [ -n "$LOCK" ]; then flock "$LOCK" "$@"; else "$@"; fi; }

for side in $SIDES; do
  uptime | tee "$OUT/$side.uptime"
  case $side in
    atvla)
      cargo build --release -q -p atvla-train --example bench_train
      BIN=${CARGO_TARGET_DIR:-target}/release/examples/bench_train
      echo "== atvla: batch $BATCH, $CAMERAS camera(s), $DTYPE base, LoRA r=$RANK, recompute $RECOMPUTE"
      locked /usr/bin/time -v env RAYON_NUM_THREADS="$THREADS" "$BIN" --preset pi0 --dtype "$DTYPE" \
          --lora-rank "$RANK" --recompute "$RECOMPUTE" --batch "$BATCH" --cameras "$CAMERAS" \
          --steps "$STEPS" > "$OUT/atvla.json" 2> "$OUT/atvla.log" || echo "atvla failed: see $OUT/atvla.log"
      ;;
    atvla-stage2)
      cargo build --release -q -p atvla-train --example bench_train
      BIN=${CARGO_TARGET_DIR:-target}/release/examples/bench_train
      echo "== atvla stage 2: batch $BATCH, 2 cameras + crops ($CROPS), $DTYPE base, LoRA r=$RANK, recompute $RECOMPUTE"
      locked /usr/bin/time -v env RAYON_NUM_THREADS="$THREADS" "$BIN" --preset atvla --stage2 --crops "$CROPS" \
          --dtype "$DTYPE" --lora-rank "$RANK" --recompute "$RECOMPUTE" --batch "$BATCH" --cameras 2 \
          --steps "$STEPS" > "$OUT/atvla-stage2.json" 2> "$OUT/atvla-stage2.log" || echo "atvla-stage2 failed: see $OUT/atvla-stage2.log"
      ;;
    lerobot)
      if [ ! -x "$PY" ]; then
        echo "needs the golden venv (Python >= 3.12 + lerobot[pi]==0.6.1): see scripts/golden/README.md" >&2
        exit 1
      fi
      GC=$([ "$RECOMPUTE" = on ] && echo on || echo off)
      echo "== LeRobot: batch $BATCH, $CAMERAS camera(s), $DTYPE, mode $LR_MODE, gradient checkpointing $GC"
      locked /usr/bin/time -v env OMP_NUM_THREADS="$THREADS" "$PY" scripts/bench/lerobot_train_step.py \
          --sizes real --dtype "$DTYPE" --mode "$LR_MODE" --lora-rank "$RANK" --gradient-checkpointing "$GC" \
          --batch "$BATCH" --cameras "$CAMERAS" --steps "$STEPS" --threads "$THREADS" \
          > "$OUT/lerobot.json" 2> "$OUT/lerobot.log" || echo "lerobot failed: see $OUT/lerobot.log"
      ;;
    *) echo "unknown side $side" >&2; exit 1 ;;
  esac
  grep -E "Maximum resident|Exit status|Elapsed" "$OUT/$side.log" || true
  tail -n 4 "$OUT/$side.log" | grep -v "^\s" || true
done
for side in $SIDES; do
  [ -s "$OUT/$side.json" ] && grep -E '"(s_per_step|train_s_per_step|samples_per_s|peak_rss_bytes|params_trainable|params_total)"' "$OUT/$side.json" \
      | sed "s/^/$side /"
done
