#!/usr/bin/env python
"""Gradient fixtures: LeRobot 0.6.1's flow-matching loss and `loss.backward()` on a golden model.

Loads a committed golden fixture model (`PI0Policy.from_pretrained` of a directory written by
gen_pi0_fixtures.py), takes its observation inputs, draws action targets with a real action
dimension below `max_action_dim` (zero-padded like `PI0Policy.prepare_action`), fixed noise and
time, and computes the loss exactly as `PI0Policy.forward` does (lerobot 0.6.1
`policies/pi0/modeling_pi0.py`):

    losses = PI0Pytorch.forward(images, img_masks, lang_tokens, lang_masks, state, actions, noise, time)
    loss   = losses[:, :, :action_dim].mean()

in train mode, f32, then `loss.backward()`.  When every camera is valid it also runs
`PI0Policy.forward(batch)` itself (its noise and time samplers patched to return the fixed
tensors) and asserts the same loss and bit-identical gradients.

Writes OUT/grads.safetensors:
  inputs.images u8 [B, C, S, S, 3], inputs.image_masks u8 [B, C], inputs.lang_tokens i64 [B, L],
  inputs.lang_masks u8 [B, L], inputs.state [B, Ds]     (copied from the fixture's golden.safetensors)
  actions [B, H, A]      targets, zero beyond action_dim
  noise [B, H, A], time [B], action_dim i64 [1]
  losses [B, H, A]       PI0Pytorch.forward (element-wise)
  loss [1]               the scalar PI0Policy.forward returns
  grad.<key>             d loss / d param for the selected parameters, <key> = the checkpoint key
and OUT/source.json naming the model directory (relative to OUT).

Run on CPU, float32, 2 threads (see README.md).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pi0_sizes  # noqa: E402

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi0.modeling_pi0 import PI0Policy  # noqa: E402
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE  # noqa: E402

PWE = "model.paligemma_with_expert"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fixture", required=True, type=Path, help="golden fixture directory (model + golden.safetensors)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--action-dim", type=int, default=7, help="the dataset's real action dim (< max_action_dim)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--expert-layer", type=int, default=0)
    p.add_argument("--gemma-layer", type=int, default=0)
    p.add_argument("--siglip-layer", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    return p.parse_args(argv)


def sizes_from_atvla_json(path: Path) -> pi0_sizes.Pi0Sizes:
    j = json.loads(path.read_text())
    v, llm, ex = j["vision"], j["llm"], j["expert"]
    assert llm["depth"] == ex["depth"] and llm["head_dim"] == ex["head_dim"], "LeRobot pairs the two stacks"
    return pi0_sizes.Pi0Sizes(
        vision_width=v["hidden_size"], vision_layers=v["num_layers"], vision_heads=v["num_heads"],
        vision_mlp=v["intermediate_size"], llm_width=llm["width"], llm_mlp=llm["mlp_dim"],
        expert_width=ex["width"], expert_mlp=ex["mlp_dim"], layers=llm["depth"], head_dim=llm["head_dim"],
        heads=llm["num_heads"], kv_heads=llm["num_kv_heads"], vocab=llm["vocab_size"],
    )


def selected(a) -> list[re.Pattern]:
    """The parameters whose gradients are saved: the action head, one layer of each tower (expert, Gemma, SigLIP), the projector, and two final norms."""
    pats = [
        r"model\.(state_proj|action_in_proj|action_out_proj|action_time_mlp_in|action_time_mlp_out)\.(weight|bias)",
        rf"{PWE}\.gemma_expert\.model\.layers\.{a.expert_layer}\..*",
        rf"{PWE}\.gemma_expert\.model\.norm\.weight",
        rf"{PWE}\.paligemma\.model\.language_model\.layers\.{a.gemma_layer}\..*",
        rf"{PWE}\.paligemma\.model\.vision_tower\.vision_model\.encoder\.layers\.{a.siglip_layer}\..*",
        rf"{PWE}\.paligemma\.model\.vision_tower\.vision_model\.post_layernorm\..*",
        rf"{PWE}\.paligemma\.model\.multi_modal_projector\..*",
    ]
    return [re.compile(p) for p in pats]


def model_inputs(g: dict[str, torch.Tensor]):
    """(images NCHW f32 in [-1, 1], img_masks bool [B], lang_tokens, lang_masks bool, state): as
    gen_pi0_fixtures.py feeds them."""
    imgs = g["inputs.images"]
    images = [(imgs[:, c].permute(0, 3, 1, 2).to(torch.float32) / 255.0) * 2.0 - 1.0 for c in range(imgs.shape[1])]
    img_masks = [g["inputs.image_masks"][:, c].bool() for c in range(imgs.shape[1])]
    return images, img_masks, g["inputs.lang_tokens"], g["inputs.lang_masks"].bool(), g["inputs.state"]


def grads_of(policy, pats) -> dict[str, torch.Tensor]:
    out = {}
    for name, p in policy.named_parameters():
        if any(r.fullmatch(name) for r in pats):
            if p.grad is None:
                raise SystemExit(f"{name}: no gradient (LeRobot detached it, or it does not reach the loss)")
            out[name] = p.grad.detach().clone().contiguous()
    return out


def policy_forward_check(policy, g, actions_real, noise, time, action_dim, pats, ref_loss, ref_grads):
    """PI0Policy.forward itself, with its samplers returning the fixed noise/time: same loss, same grads."""
    model = policy.model
    orig = model.sample_noise, model.sample_time
    model.sample_noise = lambda shape, device: noise.clone()
    model.sample_time = lambda bsize, device: time.clone()
    policy.config.output_features[ACTION] = PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))
    imgs = g["inputs.images"]
    batch = {
        key: imgs[:, c].permute(0, 3, 1, 2).to(torch.float32) / 255.0
        for c, key in enumerate(policy.config.image_features)
    }
    batch[OBS_LANGUAGE_TOKENS] = g["inputs.lang_tokens"]
    batch[OBS_LANGUAGE_ATTENTION_MASK] = g["inputs.lang_masks"].bool()
    batch[OBS_STATE] = g["inputs.state"]
    batch[ACTION] = actions_real
    policy.zero_grad(set_to_none=True)
    loss, _ = policy.forward(batch)
    loss.backward()
    model.sample_noise, model.sample_time = orig
    assert torch.equal(loss.detach(), ref_loss), f"PI0Policy.forward loss {loss.item()} != {ref_loss.item()}"
    got = grads_of(policy, pats)
    for k, v in ref_grads.items():
        assert torch.equal(got[k], v), f"{k}: PI0Policy.forward gradient differs"
    print(f"PI0Policy.forward: same loss and bit-identical gradients ({len(got)} tensors)")


def main(argv=None):
    a = parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.use_deterministic_algorithms(True)
    pi0_sizes.install(sizes_from_atvla_json(a.fixture / "atvla.json"))
    policy = PI0Policy.from_pretrained(str(a.fixture), local_files_only=True)
    sd = load_file(str(a.fixture / "model.safetensors"))
    state = policy.state_dict()
    for k, v in sd.items():  # from_pretrained only warns on a mismatch
        if not torch.equal(state[k], v):
            raise SystemExit(f"{k}: checkpoint weights were not loaded")
    policy.train()
    model = policy.model
    cfg = policy.config
    if not 0 < a.action_dim < cfg.max_action_dim:
        raise SystemExit(f"--action-dim must be in 1..{cfg.max_action_dim - 1} (so the truncation is exercised)")

    g = load_file(str(a.fixture / "golden.safetensors"))
    images, img_masks, lang_tokens, lang_masks, st = model_inputs(g)
    b, h, amax = st.shape[0], cfg.chunk_size, cfg.max_action_dim
    gen = torch.Generator().manual_seed(a.seed)
    actions_real = torch.randn(b, h, a.action_dim, generator=gen, dtype=torch.float32)
    actions = torch.nn.functional.pad(actions_real, (0, amax - a.action_dim))  # = PI0Policy.prepare_action
    noise = torch.randn(b, h, amax, generator=gen, dtype=torch.float32)
    torch.manual_seed(a.seed + 1)
    time = model.sample_time(b, torch.device("cpu")).to(torch.float32)

    pats = selected(a)
    policy.zero_grad(set_to_none=True)
    losses = model.forward(images, img_masks, lang_tokens, lang_masks, st, actions, noise, time)
    loss = losses[:, :, : a.action_dim].mean()  # PI0Policy.forward: truncate, then mean
    loss.backward()
    grads = grads_of(policy, pats)
    loss = loss.detach()
    print(f"loss = {loss.item():.9g}; {len(grads)} gradients")

    if all(bool(m.all()) for m in img_masks):
        policy_forward_check(policy, g, actions_real, noise, time, a.action_dim, pats, loss, grads)
    else:
        print("a camera is masked: PI0Policy.forward cannot express that (it marks every present camera valid)")

    out = {k: g[k].contiguous() for k in
           ("inputs.images", "inputs.image_masks", "inputs.lang_tokens", "inputs.lang_masks", "inputs.state")}
    out.update({
        "actions": actions.contiguous(),
        "noise": noise,
        "time": time,
        "action_dim": torch.tensor([a.action_dim], dtype=torch.int64),
        "losses": losses.detach().contiguous(),
        "loss": loss.reshape(1),
    })
    out.update({f"grad.{k}": v for k, v in grads.items()})
    a.out.mkdir(parents=True, exist_ok=True)
    model_dir = os.path.relpath(a.fixture.resolve(), a.out.resolve())
    (a.out / "source.json").write_text(json.dumps({"model": model_dir}, indent=2) + "\n")
    args_meta = {k: str(v) for k, v in vars(a).items() if k not in ("out", "fixture")}
    save_file(out, str(a.out / "grads.safetensors"),
              metadata={"info": json.dumps({"generator": "scripts/golden/gen_pi0_grads.py", "lerobot": "0.6.1",
                                            "model": model_dir, "args": args_meta}, sort_keys=True)})
    for k, v in sorted(grads.items()):
        print(f"  {k:96s} {list(v.shape)}  max|g| = {v.abs().max().item():.3e}")


if __name__ == "__main__":
    main()
