#!/usr/bin/env bash
# The merged-LoRA export of `atvla train` is a plain LeRobot checkpoint: LeRobot 0.6.1 loads it
# (strict, every key) and computes the same actions from it as `atvla infer` does.
#
#   1. a tiny random PI0 saved by LeRobot's own save_pretrained (scripts/bench/lerobot_pi0.py --tiny)
#   2. `atvla train`: a few LoRA steps (SigLIP + Gemma + expert, plus the action head, lr 1e-2)
#      on the LIBERO fixture dataset -> OUT/checkpoints/last/pretrained_model
#   3. LeRobot sample_actions on the export and on the base, `atvla infer` on the export (and base),
#      same inputs and noise, f32
#   4. asserts: LeRobot vs atvla on the export within TOL (max |Δa|); export vs base actions apart
#      by more than MIN_DIFF; LeRobot reported no missing/unexpected keys and holds every tensor of
#      the file bit for bit; same key set / shapes / dtypes as the base; the merge touched all
#      three towers and the action head and nothing else (bar the two lm_heads π0 never uses).
#
#   PY=/path/to/lerobot-venv/bin/python BIN=target/debug/atvla scripts/golden/check_export.sh
#
# Needs the golden venv (lerobot[pi]==0.6.1, see scripts/golden/README.md) and a built atvla
# (`cargo build --release -p atvla-cli`). About two minutes on 2 CPU cores, < 1 GiB of RAM.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv-golden/bin/python}
BIN=${BIN:-target/release/atvla}
W=${W:-scratch/check-export}
THREADS=${THREADS:-2}
STEPS=${STEPS:-3}
TOL=${TOL:-1e-5}
MIN_DIFF=${MIN_DIFF:-1e-2}
DATASET=crates/atvla-dataset/tests/fixtures/v30_images
TOKENIZER=crates/atvla/tests/fixtures/tokenizer/tokenizer.json

if [ ! -x "$PY" ]; then
  echo "needs the golden venv (Python >= 3.12 + lerobot[pi]==0.6.1): see scripts/golden/README.md" >&2
  exit 1
fi
if [ ! -x "$BIN" ]; then
  echo "needs a built atvla at $BIN (cargo build --release -p atvla-cli, or set BIN)" >&2
  exit 1
fi
rm -rf "$W"
mkdir -p "$W"
BASE=$W/base
RUN=$W/run
EXPORT=$RUN/checkpoints/last/pretrained_model

echo "== tiny LeRobot PI0 checkpoint (LeRobot save_pretrained) -> $BASE"
"$PY" scripts/bench/lerobot_pi0.py --make-checkpoint "$BASE" --tiny > "$W/make_checkpoint.json" 2> "$W/make_checkpoint.log"
"$PY" scripts/bench/lerobot_pi0.py --make-inputs "$W/inputs.safetensors" --tiny > /dev/null

# atvla reads the size from atvla.json (LeRobot's config.json only names gemma_2b / gemma_300m);
# LeRobot ignores the extra file. Also check the test tokenizer's ids fit the tiny vocabulary.
"$PY" - "$BASE" "$TOKENIZER" <<'EOF'
import json, pathlib, sys
d = pathlib.Path(sys.argv[1])
s = json.loads((d / "bench_sizes.json").read_text())
def gemma(w, m):
    return {"width": w, "depth": s["layers"], "mlp_dim": m, "num_heads": s["heads"],
            "num_kv_heads": s["kv_heads"], "head_dim": s["head_dim"], "rms_norm_eps": 1e-6}
cfg = {
    "vision": {"hidden_size": s["vision_width"], "intermediate_size": s["vision_mlp"],
               "num_layers": s["vision_layers"], "num_heads": s["vision_heads"], "patch_size": 14,
               "image_size": 224, "num_registers": 0, "layer_norm_eps": 1e-6},
    "llm": {**gemma(s["llm_width"], s["llm_mlp"]), "vocab_size": s["vocab"]},
    "expert": gemma(s["expert_width"], s["expert_mlp"]),
    "max_state_dim": 32, "max_action_dim": 32, "action_horizon": 50, "max_token_len": 48,
    "num_steps": 10,
}
(d / "atvla.json").write_text(json.dumps(cfg, indent=2) + "\n")
tok = json.loads(pathlib.Path(sys.argv[2]).read_text())
ids = list(tok["model"]["vocab"].values()) + [t["id"] for t in tok.get("added_tokens", [])]
if max(ids) >= s["vocab"]:
    sys.exit(f"tokenizer ids go up to {max(ids)}, the tiny vocab is {s['vocab']}")
print(f"tokenizer ids 0..{max(ids)} fit the tiny vocab ({s['vocab']})")
EOF

cat > "$W/train.json" <<EOF
{
  "steps": $STEPS, "batch_size": 2, "accumulation": 1, "seed": 0, "base_dtype": "checkpoint",
  "recompute": true, "save_every": $STEPS, "log_every": 1,
  "trainable": {"registers": false, "action_head": true, "crop_pos_mlp": false,
    "lora": {"rank": 4, "alpha": 8, "siglip": true, "gemma": true, "expert": true}},
  "optimizer": {"betas": [0.9, 0.95], "eps": 1e-8, "weight_decay": 0.0, "max_grad_norm": null},
  "schedule": {"kind": "constant", "lr": 1e-2},
  "data": {"embodiment": "libero", "workers": 1, "queue": 2}
}
EOF
echo "== atvla train ($STEPS LoRA steps, lr 1e-2) -> $RUN"
"$BIN" --threads "$THREADS" train --config "$W/train.json" --dataset "$DATASET" --checkpoint "$BASE" \
    --out "$RUN" --tokenizer "$TOKENIZER" --no-progress > "$W/train.log" 2>&1 \
  || { tail -20 "$W/train.log" >&2; exit 1; }
for f in model.safetensors atvla.json config.json norm_stats.json tokenizer.json; do
  [ -f "$EXPORT/$f" ] || { echo "export lacks $f" >&2; exit 1; }
done
cp "$BASE/bench_sizes.json" "$EXPORT/"  # tells lerobot_pi0.py how to shrink LeRobot's PI0

for name in export base; do
  dir=$EXPORT; [ "$name" = base ] && dir=$BASE
  echo "== LeRobot sample_actions on the $name"
  "$PY" scripts/bench/lerobot_pi0.py --checkpoint "$dir" --inputs "$W/inputs.safetensors" \
      --out-actions "$W/lerobot_$name.safetensors" --dtype f32 --threads "$THREADS" --repeat 1 \
      > "$W/lerobot_$name.json" 2> "$W/lerobot_$name.log" \
    || { tail -20 "$W/lerobot_$name.log" >&2; exit 1; }
  echo "== atvla infer on the $name"
  "$BIN" --threads "$THREADS" infer --checkpoint "$dir" --inputs "$W/inputs.safetensors" \
      --out "$W/atvla_$name.safetensors" --dtype f32 > "$W/atvla_$name.log" 2>&1 \
    || { tail -20 "$W/atvla_$name.log" >&2; exit 1; }
done

echo "== checks"
"$PY" - "$W" "$BASE" "$EXPORT" "$TOL" "$MIN_DIFF" <<'EOF'
import contextlib, io, json, os, pathlib, re, sys
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
import numpy as np
import torch
from safetensors.numpy import load_file

w, base, export = (pathlib.Path(p) for p in sys.argv[1:4])
tol, min_diff = float(sys.argv[4]), float(sys.argv[5])
fail = []

def check(ok, msg):
    print(("ok   " if ok else "FAIL ") + msg)
    if not ok:
        fail.append(msg)

# (3) LeRobot's own report of the strict load_state_dict, for the export and the base
for name in ("export", "base"):
    log = (w / f"lerobot_{name}.log").read_text()
    bad = [l for l in log.splitlines() if re.search(r"Missing keys|Unexpected keys|Could not load|Returning model without", l)]
    check("All keys loaded successfully!" in log and not bad,
          f"LeRobot loaded the {name} with no missing/unexpected keys" + (f": {bad}" if bad else ""))

# every tensor of the export's file is in LeRobot's model, bit for bit, in the file's dtype
sys.path.insert(0, "scripts/golden")
import pi0_sizes
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.modeling_pi0 import PI0Policy
pi0_sizes.install(pi0_sizes.Pi0Sizes(**json.loads((export / "bench_sizes.json").read_text())))
cfg = PreTrainedConfig.from_pretrained(str(export), local_files_only=True)
cfg.device = "cpu"
with contextlib.redirect_stdout(io.StringIO()):
    policy = PI0Policy.from_pretrained(str(export), config=cfg, local_files_only=True)
sd = policy.state_dict()
fe = load_file(str(export / "model.safetensors"))
not_in_model = sorted(set(fe) - set(sd))
not_in_file = sorted(set(sd) - set(fe))
differ = [k for k in fe if k in sd and not np.array_equal(fe[k], sd[k].numpy())]
dtypes = {str(v.dtype) for v in fe.values()}
check(not not_in_model and not not_in_file and not differ,
      f"LeRobot's PI0 holds all {len(fe)} tensors of the export as written"
      f" (file-only {not_in_model[:3]}, model-only {not_in_file[:3]}, differ {differ[:3]}); file dtypes {sorted(dtypes)}")

# the export vs the base file: same layout; the merge changed the LoRA'd towers and the head
fb = load_file(str(base / "model.safetensors"))
check(sorted(fb) == sorted(fe), f"export has the base's {len(fb)} keys")
layout = [k for k in fb if k in fe and (fb[k].shape != fe[k].shape or fb[k].dtype != fe[k].dtype)]
check(not layout, f"export has the base's shapes and dtypes {layout[:3]}")
changed = {k for k in fb if k in fe and not np.array_equal(fb[k], fe[k])}
groups = {
    # LoRA'd projection weights (their biases must stay as they were)
    "SigLIP": r"vision_tower\..*\.(self_attn|mlp)\.\w+\.weight$",
    "Gemma": r"language_model\.layers\..*\.(self_attn|mlp)\.\w+\.weight$",
    "expert": r"gemma_expert\.model\.layers\..*\.(self_attn|mlp)\.\w+\.weight$",
    "action head": r"^model\.(action_in_proj|action_out_proj|action_time_mlp_in|action_time_mlp_out|state_proj)\.",
}
for g, pat in groups.items():
    ks = [k for k in fb if re.search(pat, k)]
    n = sum(k in changed for k in ks)
    dmax = max((float(np.abs(fb[k] - fe[k]).max()) for k in ks), default=0.0)
    check(n > 0, f"{g}: {n}/{len(ks)} tensors changed by the merge (max |Δw| {dmax:.3g})")
# (Gemma's last layer: only k/v move, since nothing reads the prefix's queries or outputs there.)
# π0 never reads the two lm_heads: atvla writes the tied embedding as PaliGemma's lm_head and a
# zero expert lm_head (atvla::model::checkpoint::save) instead of copying the base's.
unused = {"model.paligemma_with_expert.paligemma.lm_head.weight",
          "model.paligemma_with_expert.gemma_expert.lm_head.weight"}
other = sorted(k for k in changed if k not in unused and not any(re.search(p, k) for p in groups.values()))
check(not other, f"nothing outside the trained groups changed {other[:5]}")
rewritten = sorted(changed & unused)
if rewritten:
    print(f"note rewritten, unused by π0: {[k.split('.', 2)[-1] for k in rewritten]}")

# (1) and (2): the actions
act = {p.stem: load_file(str(p))["actions"] for p in w.glob("*_*.safetensors") if p.stem.startswith(("lerobot_", "atvla_"))}
for k, v in act.items():
    check(v.shape == (1, 50, 32) and np.isfinite(v).all(), f"{k}: actions {v.shape}, finite")
d_export = float(np.abs(act["lerobot_export"] - act["atvla_export"]).max())
d_base = float(np.abs(act["lerobot_base"] - act["atvla_base"]).max())
d_merge = float(np.abs(act["lerobot_export"] - act["lerobot_base"]).max())
scale = float(np.abs(act["lerobot_export"]).max())
check(d_export <= tol, f"export: LeRobot vs atvla max|Δa| = {d_export:.3g} (bound {tol:g}; max|a| {scale:.3g})")
check(d_base <= tol, f"base:   LeRobot vs atvla max|Δa| = {d_base:.3g} (bound {tol:g})")
check(d_merge >= min_diff, f"export vs base (LeRobot) max|Δa| = {d_merge:.3g} (must be >= {min_diff:g}: the merge is not a no-op)")
if fail:
    sys.exit(f"{len(fail)} check(s) failed")
print("PASS")
EOF
