#!/usr/bin/env bash
# Demo-size training speed on this CPU (not a test): the embedded demo's from-scratch π0
# (`Pi0Config::demo`, ≈1.1 M parameters) as `atvla demo train` trains it.
#
#   1. `bench_train --preset demo --full`: the training step alone on a synthetic batch, with the
#      step's model FLOPs, the GFLOP/s achieved and this machine's sgemm in the same run;
#   2. `atvla train` on recorded demonstrations with the demo's from-scratch config
#      (`demo_train::pretrain_config`: batch 8, f32, everything but the vision tower trained,
#      `L_cp` and `L_ag` on; steps and warm-up shortened): what a user's run gets, data loading
#      included. Median `samples_per_s` of `metrics.jsonl` after step 30.
#
#   scripts/bench/train_demo.sh                      # this checkout's release build
#   BIN=/path/to/old/atvla BENCH=/path/to/old/bench_train scripts/bench/train_demo.sh
#   BIN=/path/to/old/atvla BENCH=- SHARDS=1 scripts/bench/train_demo.sh   # the user's run only
#   THREADS=1 DEMOS=64 STEPS=150 OUT=bench-out/train_demo scripts/bench/train_demo.sh
#   PROFILE=1 scripts/bench/train_demo.sh            # also: where the training thread's time goes
#   SHARDS=1 scripts/bench/train_demo.sh             # one shard (builds before row shards: SHARDS=1)
#   LAMBDA_AG=0 LAMBDA_CP=0 scripts/bench/train_demo.sh   # the user's run without L_ag / L_cp
#   PROFILE=1 PROFILE_THREADS=2 scripts/bench/train_demo.sh  # profile on 2 threads, per thread
#
# BIN / BENCH name other builds (e.g. an older commit's `target/release/atvla` and
# `examples/bench_train`), so two versions can run side by side on one machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
THREADS=${THREADS:-2}
# Row shards of each batch computed at once (`shards` of the config, as `atvla demo train` sets
# it); 1 leaves the option out, so builds from before it existed run the same command.
SHARDS=${SHARDS:-2}
SHARD_ARGS=()
[ "$SHARDS" != 1 ] && SHARD_ARGS=(--shards "$SHARDS")
DEMOS=${DEMOS:-64}
STEPS=${STEPS:-150}
OUT=${OUT:-bench-out/train_demo}
TARGET=${CARGO_TARGET_DIR:-target}
if [ -z "${BIN:-}" ] || [ -z "${BENCH:-}" ]; then
  cargo build --release -q -p atvla-cli
  cargo build --release -q -p atvla-train --example bench_train
fi
BIN=${BIN:-$TARGET/release/atvla}
BENCH=${BENCH:-$TARGET/release/examples/bench_train}
mkdir -p "$OUT"
uptime | tee "$OUT/uptime"

if [ "$BENCH" = - ]; then
  # Builds whose bench_train predates `--preset demo --full` (before 2026-12-22) time the
  # user's run below only.
  echo "== bench_train skipped (BENCH=-)"
else
echo "== bench_train --preset demo --full (synthetic batch of 8)"
RAYON_NUM_THREADS=$THREADS "$BENCH" --preset demo --full --dtype f32 --recompute off \
  --batch 8 --steps 40 "${SHARD_ARGS[@]}" > "$OUT/bench_train.json" 2> "$OUT/bench_train.stderr"
python3 - "$OUT/bench_train.json" <<'PY'
import json, statistics, sys
d = json.load(open(sys.argv[1]))
s = statistics.median(d["step_s"][2:])
print(f"s/step (median of steps 3-40) {s:.4f}, samples/s {8 / s:.1f}")
for k in ("step_gflop", "achieved_gflop_s", "sgemm_gflop_s_model_shape", "sgemm_gflop_s_1024"):
    if k in d:
        print(f"{k} {d[k]:.2f}")
PY
fi

DATA=$OUT/data
if [ ! -f "$DATA/seeds.json" ]; then
  rm -rf "$DATA"
  "$BIN" demo record --out "$DATA" --episodes "$DEMOS" --seed-start 0 > "$OUT/record.log" 2>&1
fi
rm -rf "$OUT/base"
"$BIN" dev init-random --preset demo --out "$OUT/base" --seed 0 --init train > "$OUT/init.log" 2>&1
# The demo's prompts are in the repository's small tokenizer, as `atvla demo train` uses it.
cp crates/atvla-sim/assets/tokenizer.json "$OUT/base/tokenizer.json"
python3 - "$OUT/train.json" "$STEPS" "$SHARDS" "${LAMBDA_AG:-1.0}" "${LAMBDA_CP:-1.0}" <<'PY'
import json, sys
steps, shards = int(sys.argv[2]), int(sys.argv[3])
lambda_ag, lambda_cp = float(sys.argv[4]), float(sys.argv[5])
cfg = {
    "steps": steps, "batch_size": 8, "accumulation": 1, "seed": 0, "base_dtype": "f32",
    "recompute": False, "save_every": 1000000, "log_every": 5,
    "trainable": {"registers": False, "last_siglip_blocks": 0, "projector": False,
                  "action_head": False, "crop_pos_mlp": False, "full": True,
                  "freeze_vision": True, "lora": None},
    "optimizer": {"betas": [0.9, 0.95], "eps": 1e-8, "weight_decay": 0.01,
                  "max_grad_norm": 1.0, "lr_scale": {}},
    "schedule": {"kind": "warmup_cosine", "peak_lr": 0.001, "decay_lr": 0.0001,
                 "warmup_steps": 20, "decay_steps": steps},
    "data": {"embodiment": "tabletop", "key_map": None, "prompt_style": "openpi",
             "workers": 2, "queue": 8, "shuffle": True, "calibration_fraction": 0.15},
    "add": {"registers": 0, "box_head": 64},
    "atvla": {"boxes": "boxes.jsonl", "camera": None, "crops": {"kind": "none"},
              "lambda_ag": lambda_ag, "lambda_cp": lambda_cp},
}
if shards != 1:
    cfg["shards"] = shards
json.dump(cfg, open(sys.argv[1], "w"), indent=1)
PY
echo "== atvla train, the demo's from-scratch config, $DEMOS demonstrations, $STEPS steps"
rm -rf "$OUT/train"
ATVLA_THREADS=$THREADS "$BIN" train --config "$OUT/train.json" --dataset "$DATA" \
  --checkpoint "$OUT/base" --out "$OUT/train" --no-progress > "$OUT/train.log" 2>&1
python3 - "$OUT/train/metrics.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
late = [r for r in rows if r["step"] > 30]
print(f"s/step (median after step 30) {statistics.median(r['step_s'] for r in late):.4f}, "
      f"samples/s {statistics.median(r['samples_per_s'] for r in late):.1f}, "
      f"peak RSS {max(r.get('peak_rss_bytes', 0) for r in rows) / 2**20:.0f} MiB")
PY

if [ "${PROFILE:-0}" = 1 ]; then
  # The same run under `perf record` (Debian's linux-perf) on PROFILE_THREADS compute threads
  # (1 by default): each thread's share of the samples and its top functions, then the busiest
  # thread's self time grouped by what the function is.
  PT=${PROFILE_THREADS:-1}
  echo "== profile: self time per thread (perf record -F 999, ATVLA_THREADS=$PT)"
  rm -rf "$OUT/train-profile"
  ATVLA_THREADS=$PT perf record -q -F 999 -o "$OUT/perf.data" "$BIN" train --config "$OUT/train.json" \
    --dataset "$DATA" --checkpoint "$OUT/base" --out "$OUT/train-profile" --no-progress \
    > "$OUT/train-profile.log" 2>&1
  perf script -i "$OUT/perf.data" -F tid,ip,sym 2>/dev/null > "$OUT/perf.txt"
  python3 - "$OUT/perf.txt" <<'PY'
import collections, sys
rows = []
for line in open(sys.argv[1]):
    p = line.split(None, 2)
    if len(p) >= 2:
        rows.append((p[0], p[2].strip() if len(p) > 2 else "?"))
threads = collections.Counter(t for t, _ in rows)
for t, v in threads.most_common(5):
    top = collections.Counter(s for u, s in rows if u == t).most_common(4)
    print(f"thread {t}: {100 * v / len(rows):.1f} % of the samples; "
          + ", ".join(f"{100 * k / v:.0f} % {s[:60]}" for s, k in top))
main = threads.most_common(1)[0][0]
groups = [
    ("MKL sgemm: linear layers and their dX, dW", ("sgemm", "mkl_blas")),
    ("candle's own gemm (batched products it runs itself)", ("gemm_f32", "gemm_common", "gemm::")),
    ("page faults", ("clear_page", "page_fault", "folio")),
    ("memset: zero tensors", ("memset",)),
    ("strided copies", ("copy_strided", "memmove", "memcpy")),
    ("candle's element-wise binary ops", ("binary_map",)),
    ("candle's unary ops and reductions", ("unary_map", "Map1", "affine", "expf", "tanh", "expm1", "fmaf", "vec_sum")),
    ("allocator", ("mi_", "malloc", "free")),
    ("our kernels (rayon closures)", ("call_mut", "onepass", "act::")),
    ("scheduling and waits", ("sched", "futex", "yield", "spin", "Barrier")),
]
def group(sym):
    return next((name for name, keys in groups if any(k in sym for k in keys)), "other")
c = collections.Counter(group(s) for t, s in rows if t == main)
n = sum(c.values())
print(f"{n} samples of the busiest thread")
for name, v in c.most_common():
    print(f"{100 * v / n:5.1f} %  {name}")
PY
fi
