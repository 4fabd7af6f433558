#!/usr/bin/env python3
"""The models directory `atvla demo --models` reads for refine_50k.sh: the committed models'
manifest with the external-crop and AtVLA entries replaced (their updates after π0, τ*), a note
saying what the two are, the calibration's evidence and every run's curves (training/external-crop:
the 50 000 updates; training/atvla: the 5 000 after them), with no machine path in the copy.
Usage: models_dir.py COMMITTED_MODELS OUT 50K_RUN CONTINUED_RUN CALIBRATION_DIR ATVLA_POLICY
(ATVLA_POLICY: the continued model as `atvla calibrate --out-policy` wrote it, with τ* and K_r)."""
import json, shutil, sys
from pathlib import Path
models, out, ext_run, atv_run, cal, atv = map(Path, sys.argv[1:])
ext = ext_run / "stage2/phase-a/checkpoints/049700/pretrained_model"
kr = json.loads((atv / "embodiment.json").read_text())["atvla"].get("refine_samples", 1)
run_seed = json.loads((ext_run / "stage2/phase-a/train_config.json").read_text())["seed"]
for v, run in [("external-crop", ext_run), ("atvla", atv_run)]:
    for st in ["stage1", "stage2"]:
        d = run / st / "phase-a"
        if d.is_dir():
            dst = out / "training" / v / f"{st}-phase-a"
            dst.mkdir(parents=True, exist_ok=True)
            for f in ["metrics.jsonl", "loss.png"]:
                shutil.copy(d / f, dst / f)
for v in ["pretrain", "pi0", "registers"]:
    shutil.copytree(models / "training" / v, out / "training" / v, dirs_exist_ok=True)
man = json.loads((models / "manifest.json").read_text())
tau = json.loads((cal / "calibration.json").read_text())["tau"]
src = {"pi0": models / "pi0", "registers": models / "registers", "external-crop": ext,
       "atvla": atv}
steps = {"external-crop": 300 + 49_700, "atvla": 300 + 49_700 + 5_000}
for e in man["models"]:
    v = e["variant"]
    shutil.copytree(src[v], out / v, dirs_exist_ok=True)
    e["dir"] = v
    e["curriculum_steps"] = steps.get(v, e["curriculum_steps"])
    e["tau"] = tau if v == "atvla" else None
man["setting"] = "paper-length crop"
man["command"] = "scripts/demo/over-target/refine_50k.sh"
man["note"] = (
    "pi0 and + registers are the committed `atvla demo train --seed 0` models. The external-crop "
    "model is that pi0 post-trained on ground-truth crops for the paper's 50 000 crop updates "
    "(stage 1 300, stage 2 49 700; the over-target demonstrations, scripts/demo/over-target/"
    f"paper_length.sh, {ext_run.name}, training seed {run_seed}; the seed above is atvla demo "
    "train's); the AtVLA model is that model given AtVLA's stage-2 "
    "curriculum on the full task's demonstrations for 5 000 more updates (rollout crops and crop "
    "dropout ramped in, L_ag on b^gt; atvla-stage2.json). It has no registers: it is AtVLA's "
    "refinement path at the paper's crop length, not the curriculum's AtVLA variant. "
    + (
        "A fired call draws one chunk on the crop-extended prefix (the paper's K_r = 1)."
        if kr == 1
        else f"A fired call draws K_r = {kr} chunks on the crop-extended prefix and executes "
        "their mean (ours; the paper draws one), and tau* was calibrated so."
    )
)
(out / "calibration").mkdir(parents=True, exist_ok=True)
shutil.copy(cal / "u_vs_delta_e.png", out / "calibration" / "u_vs_delta_e.png")
# The published copy names no machine path (as `atvla demo train` writes it).
text = (cal / "calibration.json").read_text()
for p in [str(out.parent) + "/", str(out.parent.resolve()) + "/"]:
    text = text.replace(p, "")
(out / "calibration" / "calibration.json").write_text(text)
(out / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
print(f"{out}: tau* = {tau}")
