#!/usr/bin/env python
"""CPU benchmark of LeRobot 0.6.1's PyTorch pi0 (the reference side of the Rust benchmark).

  # 1. random checkpoint at the published size (gemma_2b + gemma_300m + SigLIP So400m, f32, ~14 GB)
  python scripts/bench/lerobot_pi0.py --make-checkpoint scratch/pi0_random
  # 2. inputs: 1 camera, H = 50, 48 tokens (names as in golden.safetensors inputs.*)
  python scripts/bench/lerobot_pi0.py --make-inputs scratch/bench_inputs.safetensors
  # 3. run model-level sample_actions with the fixed noise
  python scripts/bench/lerobot_pi0.py --checkpoint scratch/pi0_random --inputs scratch/bench_inputs.safetensors \
      --threads 2 --repeat 3 --dtype f32 --out-actions scratch/actions_f32.safetensors

`--tiny` (with --make-checkpoint / --make-inputs) builds the small golden-fixture sizes instead, for
testing this script; the sizes are recorded in DIR/bench_sizes.json and picked up by --checkpoint.
Prints one JSON object on stdout (per-call seconds, peak RSS, ...).  Offline only.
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
from safetensors.torch import load_file, save_file  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "golden"))
import pi0_sizes  # noqa: E402

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.configs import PreTrainedConfig  # noqa: E402
from lerobot.policies.pi0.configuration_pi0 import PI0Config  # noqa: E402
from lerobot.policies.pi0.modeling_pi0 import PI0Policy  # noqa: E402

SIZES_FILE = "bench_sizes.json"
TINY = pi0_sizes.Pi0Sizes(
    vision_width=32, vision_layers=2, vision_heads=2, vision_mlp=64,
    llm_width=64, llm_mlp=128, expert_width=32, expert_mlp=64,
    layers=2, head_dim=8, heads=8, kv_heads=1, vocab=512,
)


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def current_rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return -1


def make_config(chunk: int, image_size: int = 224) -> PI0Config:
    return PI0Config(
        input_features={
            "observation.images.base_0_rgb": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(32,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))},
        device="cpu",
        push_to_hub=False,
        dtype="float32",
        chunk_size=chunk,
        n_action_steps=chunk,
    )


def cmd_make_checkpoint(a) -> dict:
    sizes = TINY if a.tiny else pi0_sizes.REAL_SIZES
    pi0_sizes.install(sizes)
    torch.manual_seed(a.seed)
    t0 = time.perf_counter()
    policy = PI0Policy(make_config(a.chunk))
    policy.eval()
    t_build = time.perf_counter() - t0
    out = Path(a.make_checkpoint)
    t0 = time.perf_counter()
    policy.save_pretrained(out)
    t_save = time.perf_counter() - t0
    (out / SIZES_FILE).write_text(json.dumps(sizes.asdict(), indent=2) + "\n")
    n_params = sum(p.numel() for p in policy.parameters())
    return {
        "checkpoint": str(out),
        "sizes": "tiny" if a.tiny else "published (gemma_2b + gemma_300m + SigLIP So400m)",
        "params": n_params,
        "file_bytes": (out / "model.safetensors").stat().st_size,
        "build_s": t_build,
        "save_s": t_save,
        "peak_rss_bytes": peak_rss_bytes(),
    }


def cmd_make_inputs(a) -> dict:
    vocab = TINY.vocab if a.tiny else pi0_sizes.REAL_SIZES.vocab
    g = torch.Generator().manual_seed(a.seed)
    b, s, l = a.batch, 224, a.tokens
    yy = torch.linspace(0, 1, s)[:, None]
    xx = torch.linspace(0, 1, s)[None, :]
    base = torch.stack([255 * xx * torch.ones_like(yy), 255 * yy * torch.ones_like(xx), 255 * (xx + yy) / 2], -1)
    images = (base[None, None] + torch.randn(b, 1, s, s, 3, generator=g) * 20).round().clamp(0, 255).to(torch.uint8)
    tokens = torch.randint(3, vocab, (b, l), generator=g)
    tokens[:, 0] = 2
    masks = torch.zeros(b, l, dtype=torch.uint8)
    masks[:, : a.valid_tokens] = 1
    tokens[:, a.valid_tokens :] = 0
    t = {
        "inputs.images": images.contiguous(),
        "inputs.image_masks": torch.ones(b, 1, dtype=torch.uint8),
        "inputs.lang_tokens": tokens.to(torch.int64),
        "inputs.lang_masks": masks,
        "inputs.state": torch.randn(b, 32, generator=g),
        "inputs.noise": torch.randn(b, a.chunk, 32, generator=g),
    }
    save_file(t, a.make_inputs)
    return {"inputs": a.make_inputs, **{k: list(v.shape) for k, v in t.items()}}


def cmd_run(a) -> dict:
    ckpt = Path(a.checkpoint)
    sizes_path = ckpt / SIZES_FILE
    sizes = pi0_sizes.Pi0Sizes(**json.loads(sizes_path.read_text())) if sizes_path.exists() else pi0_sizes.REAL_SIZES
    pi0_sizes.install(sizes)

    config = PreTrainedConfig.from_pretrained(str(ckpt), local_files_only=True)
    config.dtype = {"f32": "float32", "bf16": "bfloat16"}[a.dtype]
    config.device = a.device
    rss0 = current_rss_bytes()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints banners; keep stdout pure JSON
        policy = PI0Policy.from_pretrained(str(ckpt), config=config, local_files_only=True)
    policy.eval()
    t_load = time.perf_counter() - t0
    # LeRobot's from_pretrained only prints a warning (and keeps random weights) when keys do not
    # match: make sure the file's weights are really in the model.
    from safetensors import safe_open

    with safe_open(str(ckpt / "model.safetensors"), "pt") as f:
        sd = policy.state_dict()
        for key in ("model.state_proj.weight",
                    "model.paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj.weight"):
            if not torch.equal(f.get_tensor(key).to(sd[key].dtype), sd[key]):
                raise SystemExit(f"{key}: checkpoint weights were not loaded into the LeRobot model")
    model = policy.model
    rss_loaded = current_rss_bytes()

    inp = {k: v.to(a.device) for k, v in load_file(a.inputs).items()}
    imgs = inp["inputs.images"]  # [B, C, H, W, 3] uint8
    images = [(imgs[:, c].permute(0, 3, 1, 2).to(torch.float32) / 255.0) * 2.0 - 1.0 for c in range(imgs.shape[1])]
    img_masks = [inp["inputs.image_masks"][:, c].bool() for c in range(imgs.shape[1])]
    lang_tokens = inp["inputs.lang_tokens"]
    lang_masks = inp["inputs.lang_masks"].bool()
    state = inp["inputs.state"]
    noise = inp["inputs.noise"]

    # per-call timers around the PaliGemmaWithExpert forward (call 0 = prefix prefill, then one per step)
    def sync():
        # CUDA kernels run asynchronously: time only what has finished.
        if a.device.startswith("cuda"):
            torch.cuda.synchronize()

    pwe = model.paligemma_with_expert
    fwd_times: list[float] = []
    vis_times: list[float] = []
    orig_fwd, orig_img = pwe.forward, pwe.embed_image

    def timed_fwd(*args, **kw):
        t = time.perf_counter()
        r = orig_fwd(*args, **kw)
        fwd_times.append(time.perf_counter() - t)
        return r

    def timed_img(*args, **kw):
        t = time.perf_counter()
        r = orig_img(*args, **kw)
        vis_times.append(time.perf_counter() - t)
        return r

    pwe.forward, pwe.embed_image = timed_fwd, timed_img

    calls = []
    actions = None
    for _ in range(a.repeat):
        fwd_times.clear()
        vis_times.clear()
        sync()
        t = time.perf_counter()
        with torch.no_grad():
            actions = model.sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise=noise.clone())
        sync()
        total = time.perf_counter() - t
        calls.append(
            {
                "total_s": total,
                "vision_s": sum(vis_times),
                "prefill_s": fwd_times[0] if fwd_times else None,
                "denoise_steps_s": fwd_times[1:],
            }
        )
    pwe.forward, pwe.embed_image = orig_fwd, orig_img

    if a.out_actions:
        save_file({"actions": actions.to(torch.float32).cpu().contiguous()}, a.out_actions)
    totals = [c["total_s"] for c in calls]
    return {
        "checkpoint": str(ckpt),
        "dtype": a.dtype,
        "device": a.device,
        "peak_device_bytes": torch.cuda.max_memory_allocated() if a.device.startswith("cuda") else None,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "batch": int(state.shape[0]),
        "cameras": len(images),
        "prefix_len": int(sum(x.shape[1] for x in [lang_tokens]) + 256 * len(images)),
        "load_s": t_load,
        "per_call_s": totals,
        "min_s": min(totals),
        "calls": calls,
        "rss_before_load_bytes": rss0,
        "rss_after_load_bytes": rss_loaded,
        "peak_rss_bytes": peak_rss_bytes(),
        "actions_file": a.out_actions,
        "actions_abs_mean": float(actions.float().abs().mean()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--make-checkpoint", metavar="DIR")
    mode.add_argument("--make-inputs", metavar="FILE")
    mode.add_argument("--checkpoint", metavar="DIR")
    ap.add_argument("--inputs", metavar="FILE", help="inputs.* safetensors (with --checkpoint)")
    ap.add_argument("--out-actions", metavar="FILE", help="write the sampled actions here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--dtype", choices=["f32", "bf16"], default="f32")
    ap.add_argument("--tiny", action="store_true", help="tiny sizes (testing) for --make-checkpoint/--make-inputs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="cpu or cuda (the per-phase timers then include no sync)")
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--tokens", type=int, default=48)
    ap.add_argument("--valid-tokens", type=int, default=16)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.make_checkpoint:
        res = cmd_make_checkpoint(a)
    elif a.make_inputs:
        res = cmd_make_inputs(a)
    else:
        if not a.inputs:
            ap.error("--checkpoint needs --inputs")
        res = cmd_run(a)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
