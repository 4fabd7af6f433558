#!/usr/bin/env python
"""CPU benchmark of LeRobot 0.6.1's PyTorch pi0 training step (the reference side of
crates/atvla-train/examples/bench_train.rs).

One step is what `lerobot-train`'s `update_policy` does (lerobot 0.6.1 `scripts/lerobot_train.py`)
without the accelerator: `loss, _ = policy.forward(batch)`, `loss.backward()`,
`clip_grad_norm_(params, 1.0)`, `AdamW.step()`, `zero_grad()`, with PI0's optimiser preset
(lr 2.5e-5, betas (0.9, 0.95), eps 1e-8, weight decay 0.01).  The batch is synthetic (random
images in [0, 1], 2/3 of the prompt valid, actions of dim 14 padded to 32); noise and time are
drawn by the policy.

Trainable sets (--mode):
  lora         PEFT LoRA (rank --lora-rank, alpha = rank, no dropout) on q/k/v/o + MLP of all three
               towers (SigLIP q/k/v/out_proj/fc1/fc2, Gemma and expert q/k/v/o/gate/up/down), base
               frozen, the action head (state_proj, action_in/out_proj, action_time_mlp_in/out)
               trained in full: the same set as bench_train.rs.  Needs `peft` (lerobot[peft]).
               `get_peft_model` is applied directly: LeRobot's `wrap_with_peft` refuses a model
               without `pretrained_path`.
  expert-only  PI0Config(train_expert_only=True, freeze_vision_encoder=True): expert + action head in full.
  full         everything in full (as lerobot-train by default).

  python scripts/bench/lerobot_train_step.py --sizes real --dtype bf16 --mode lora --batch 4 --steps 3

--gradient-checkpointing on (default) sets PI0Config.gradient_checkpointing.  Weights are random
(PI0Policy(config)), or --checkpoint DIR (PI0Policy.from_pretrained).  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "golden"))
import pi0_sizes  # noqa: E402

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi0.configuration_pi0 import PI0Config  # noqa: E402
from lerobot.policies.pi0.modeling_pi0 import PI0Policy  # noqa: E402
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE  # noqa: E402

TINY = pi0_sizes.Pi0Sizes(
    vision_width=32, vision_layers=2, vision_heads=2, vision_mlp=64,
    llm_width=64, llm_mlp=128, expert_width=32, expert_mlp=64,
    layers=2, head_dim=8, heads=8, kv_heads=1, vocab=512,
)
CAMERAS = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
           "observation.images.right_wrist_0_rgb"]
ACTION_DIM = 14
HEAD = ["state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out"]
# PEFT matches target_modules (a string) with re.fullmatch against each module's full name.
LORA_TARGETS = (
    r".*\.vision_tower\.vision_model\.encoder\.layers\.\d+\.(self_attn\.(q|k|v|out)_proj|mlp\.fc[12])"
    r"|.*\.language_model\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)"
    r"|.*\.gemma_expert\.model\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)"
)


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def current_rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def log(msg: str) -> None:
    print(f"[lerobot_train_step] {msg}: RSS {current_rss_bytes() / 2**30:.2f} GiB, "
          f"peak {peak_rss_bytes() / 2**30:.2f} GiB", file=sys.stderr, flush=True)


def make_config(a, chunk: int, tokens: int) -> PI0Config:
    feats = {CAMERAS[c]: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for c in range(a.cameras)}
    feats[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(32,))
    return PI0Config(
        input_features=feats,
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        device="cpu",
        push_to_hub=False,
        dtype={"f32": "float32", "bf16": "bfloat16"}[a.dtype],
        chunk_size=chunk,
        n_action_steps=chunk,
        tokenizer_max_length=tokens,
        gradient_checkpointing=a.gradient_checkpointing == "on",
        train_expert_only=a.mode == "expert-only",
        freeze_vision_encoder=a.mode == "expert-only",
    )


def make_batch(a, chunk: int, tokens: int, vocab: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(a.seed)
    b = a.batch
    valid = max(1, 2 * tokens // 3)
    ids = torch.randint(3, vocab, (b, tokens), generator=g)
    ids[:, valid:] = 0
    mask = torch.zeros(b, tokens, dtype=torch.bool)
    mask[:, :valid] = True
    batch = {CAMERAS[c]: torch.rand(b, 3, 224, 224, generator=g) for c in range(a.cameras)}
    batch[OBS_LANGUAGE_TOKENS] = ids
    batch[OBS_LANGUAGE_ATTENTION_MASK] = mask
    batch[OBS_STATE] = torch.randn(b, 32, generator=g)
    batch[ACTION] = torch.randn(b, chunk, ACTION_DIM, generator=g)
    return batch


def apply_lora(policy, rank: int) -> None:
    from peft import LoraConfig, get_peft_model

    for p in policy.parameters():
        p.requires_grad_(False)
    cfg = LoraConfig(r=rank, lora_alpha=rank, lora_dropout=0.0, target_modules=LORA_TARGETS, bias="none")
    get_peft_model(policy, cfg)  # injects the adapters into `policy`'s modules in place
    for name in HEAD:
        for p in getattr(policy.model, name).parameters():
            p.requires_grad_(True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", choices=["tiny", "real"], default="tiny")
    ap.add_argument("--checkpoint", metavar="DIR", help="local directory for PI0Policy.from_pretrained (offline) instead of random weights")
    ap.add_argument("--dtype", choices=["f32", "bf16"], default="bf16")
    ap.add_argument("--mode", choices=["lora", "expert-only", "full"], default="lora")
    ap.add_argument("--lora-rank", type=int, default=32)
    ap.add_argument("--gradient-checkpointing", choices=["on", "off"], default="on")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--cameras", type=int, default=1, choices=[1, 2, 3])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    sizes = TINY if a.sizes == "tiny" else pi0_sizes.REAL_SIZES
    chunk, tokens = (4, 8) if a.sizes == "tiny" else (50, 48)
    pi0_sizes.install(sizes)

    if a.checkpoint and not Path(a.checkpoint).is_dir():
        # A local directory only: a hub id would be a download, which this benchmark never does.
        sys.exit(f"--checkpoint {a.checkpoint}: not a local directory")
    t0 = time.perf_counter()
    config = make_config(a, chunk, tokens)
    with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints banners; keep stdout pure JSON
        if a.checkpoint:
            policy = PI0Policy.from_pretrained(a.checkpoint, config=config, local_files_only=True)
        else:
            policy = PI0Policy(config)
    if a.mode == "lora":
        apply_lora(policy, a.lora_rank)
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=2.5e-5, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.01)
    load_s = time.perf_counter() - t0
    log("model built")

    batch = make_batch(a, chunk, tokens, sizes.vocab)
    step_s, losses = [], []
    for i in range(a.steps):
        t = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad()
        step_s.append(time.perf_counter() - t)
        losses.append(loss.item())
        log(f"step {i + 1} ({step_s[-1]:.2f} s, loss {losses[-1]:.4f})")
    steady = step_s[1:] if len(step_s) > 1 else step_s
    mean_s = sum(steady) / len(steady)
    print(json.dumps({
        "impl": "lerobot",
        "sizes": a.sizes,
        "dtype": a.dtype,
        "mode": a.mode,
        "lora_rank": a.lora_rank if a.mode == "lora" else None,
        "gradient_checkpointing": a.gradient_checkpointing == "on",
        "batch": a.batch,
        "cameras": a.cameras,
        "steps": a.steps,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "load_s": load_s,
        "step_s": step_s,
        "s_per_step": mean_s,
        "samples_per_s": a.batch / mean_s,
        "losses": losses,
        "peak_rss_bytes": peak_rss_bytes(),
        "lora_adapters": sum(1 for n, _ in policy.named_modules() if n.endswith(".lora_A.default")),
        "params_trainable": sum(p.numel() for p in params),
        "params_total": sum(p.numel() for p in policy.parameters()),
    }, indent=1))


if __name__ == "__main__":
    main()
