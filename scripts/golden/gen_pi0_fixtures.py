#!/usr/bin/env python
"""Generate golden pi0 fixtures from LeRobot 0.6.1's PyTorch implementation.

Writes one fixture directory:
  model.safetensors, config.json   exactly what PI0Policy.save_pretrained writes
  atvla.json                       size description for the Rust side
  golden.safetensors               inputs + intermediates + outputs (see README.md)
  preprocess.safetensors           LeRobot image preprocessing (resize_with_pad + [-1, 1]); optional

Run on CPU, float32, 2 threads.  See scripts/golden/README.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pi0_sizes  # noqa: E402

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.common.vla_utils import (  # noqa: E402
    create_sinusoidal_pos_embedding,
    make_att_2d_masks,
    prepare_attention_masks_4d,
)
from lerobot.policies.pi0.configuration_pi0 import PI0Config  # noqa: E402
from lerobot.policies.pi0.modeling_pi0 import PI0Policy  # noqa: E402

CAMERA_KEYS = [
    "observation.images.base_0_rgb",
    "observation.images.left_wrist_0_rgb",
    "observation.images.right_wrist_0_rgb",
]
PATCH = 14


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras", type=int, default=1)
    p.add_argument("--masked-camera", default="none", help="camera index masked in sample 1, or 'none'")
    p.add_argument("--chunk", type=int, default=4, help="action horizon H (chunk_size)")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--tokens", type=int, default=8, help="text length L (= max_token_len)")
    p.add_argument("--valid-tokens-1", type=int, default=None, help="valid tokens in sample 1 (default L-3)")
    p.add_argument("--vision-width", type=int, default=32)
    p.add_argument("--vision-layers", type=int, default=2)
    p.add_argument("--vision-heads", type=int, default=2)
    p.add_argument("--vision-mlp", type=int, default=64)
    p.add_argument("--llm-width", type=int, default=64)
    p.add_argument("--llm-mlp", type=int, default=128)
    p.add_argument("--expert-width", type=int, default=32)
    p.add_argument("--expert-mlp", type=int, default=64)
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--head-dim", type=int, default=8)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--kv-heads", type=int, default=1)
    p.add_argument("--vocab", type=int, default=512)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--state-dim", type=int, default=32, help="max_state_dim")
    p.add_argument("--action-dim", type=int, default=32, help="max_action_dim")
    p.add_argument("--steps", type=int, default=10, help="num_inference_steps")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-preprocess", action="store_true", help="do not write preprocess.safetensors")
    p.add_argument("--preprocess-sizes", default="256x256,240x320",
                   help="comma-separated HxW sizes of the raw images in preprocess.safetensors")
    p.add_argument("--published-layout", action="store_true",
                   help="tie embed_tokens to lm_head and drop embed_tokens from model.safetensors, like the "
                        "published lerobot/pi0_* checkpoints (from_pretrained restores it from lm_head)")
    p.add_argument("--no-vision-layers", action="store_true",
                   help="omit vision.embeddings.* / vision.layer.* (per-layer SigLIP dumps) to save space")
    p.add_argument("--no-reload-check", action="store_true", help="skip the from_pretrained round trip")
    return p.parse_args(argv)


# --------------------------------------------------------------------------------------------
# model construction


def build_config(a) -> PI0Config:
    s = a.image_size
    input_features = {
        CAMERA_KEYS[c]: PolicyFeature(type=FeatureType.VISUAL, shape=(3, s, s)) for c in range(a.cameras)
    }
    input_features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(a.state_dim,))
    output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(a.action_dim,))}
    return PI0Config(
        input_features=input_features,
        output_features=output_features,
        device="cpu",
        push_to_hub=False,
        dtype="float32",
        chunk_size=a.chunk,
        n_action_steps=a.chunk,
        max_state_dim=a.state_dim,
        max_action_dim=a.action_dim,
        num_inference_steps=a.steps,
        image_resolution=(s, s),
        tokenizer_max_length=a.tokens,
    )


def sizes_from_args(a) -> pi0_sizes.Pi0Sizes:
    return pi0_sizes.Pi0Sizes(
        vision_width=a.vision_width,
        vision_layers=a.vision_layers,
        vision_heads=a.vision_heads,
        vision_mlp=a.vision_mlp,
        llm_width=a.llm_width,
        llm_mlp=a.llm_mlp,
        expert_width=a.expert_width,
        expert_mlp=a.expert_mlp,
        layers=a.layers,
        head_dim=a.head_dim,
        heads=a.heads,
        kv_heads=a.kv_heads,
        vocab=a.vocab,
    )


@torch.no_grad()
def perturb_params(policy: torch.nn.Module, gen: torch.Generator) -> None:
    """Add N(0, 0.1) to 1-D params and N(0, 0.02) to the others (in name order).

    named_parameters() de-duplicates the tied embed_tokens / lm_head, so it is perturbed once.
    """
    for _name, p in sorted(policy.named_parameters(), key=lambda kv: kv[0]):
        std = 0.1 if p.dim() == 1 else 0.02
        p.add_(torch.randn(p.shape, generator=gen, dtype=torch.float32) * std)


def atvla_json(a) -> dict:
    return {
        "vision": {
            "hidden_size": a.vision_width,
            "intermediate_size": a.vision_mlp,
            "num_layers": a.vision_layers,
            "num_heads": a.vision_heads,
            "patch_size": PATCH,
            "image_size": a.image_size,
            "num_registers": 0,
            "layer_norm_eps": 1e-6,
        },
        "llm": {
            "width": a.llm_width,
            "depth": a.layers,
            "mlp_dim": a.llm_mlp,
            "num_heads": a.heads,
            "num_kv_heads": a.kv_heads,
            "head_dim": a.head_dim,
            "vocab_size": a.vocab,
            "rms_norm_eps": 1e-6,
        },
        "expert": {
            "width": a.expert_width,
            "depth": a.layers,
            "mlp_dim": a.expert_mlp,
            "num_heads": a.heads,
            "num_kv_heads": a.kv_heads,
            "head_dim": a.head_dim,
            "rms_norm_eps": 1e-6,
        },
        "max_state_dim": a.state_dim,
        "max_action_dim": a.action_dim,
        "action_horizon": a.chunk,
        "max_token_len": a.tokens,
        "num_steps": a.steps,
    }


# --------------------------------------------------------------------------------------------
# inputs


def make_image_u8(gen: torch.Generator, h: int, w: int) -> torch.Tensor:
    """Structured HWC uint8 image: random smooth gradients + sinusoid + noise."""
    yy = torch.linspace(0.0, 1.0, h, dtype=torch.float64)[:, None]
    xx = torch.linspace(0.0, 1.0, w, dtype=torch.float64)[None, :]
    chans = []
    for _ in range(3):
        c = torch.rand(6, generator=gen, dtype=torch.float64)
        base = 255.0 * (c[0] * xx + c[1] * yy + c[2] * xx * yy) / (c[0] + c[1] + c[2] + 1e-9)
        wave = 40.0 * torch.sin(2 * math.pi * (c[3] * 6 * xx + c[4] * 6 * yy) + 6.28 * c[5])
        chans.append(base + wave)
    img = torch.stack(chans, dim=-1)
    img = img + torch.randn(img.shape, generator=gen, dtype=torch.float64) * 12.0
    return img.round().clamp(0, 255).to(torch.uint8)


def u8_to_model_float(img_u8_bhwc: torch.Tensor) -> torch.Tensor:
    """The exact float image fed to LeRobot: NCHW, (u8 / 255) * 2 - 1 in float32."""
    return (img_u8_bhwc.permute(0, 3, 1, 2).to(torch.float32) / 255.0) * 2.0 - 1.0


def make_inputs(a, gen: torch.Generator) -> dict[str, torch.Tensor]:
    b, c, s, l = a.batch, a.cameras, a.image_size, a.tokens
    images = torch.stack(
        [torch.stack([make_image_u8(gen, s, s) for _ in range(c)]) for _ in range(b)]
    )  # [B, C, H, W, 3]
    image_masks = torch.ones(b, c, dtype=torch.uint8)
    if a.masked_camera not in (None, "none", ""):
        mc = int(a.masked_camera)
        assert 0 <= mc < c and b >= 2, "masked camera needs batch >= 2 and a valid index"
        image_masks[1, mc] = 0
    lang_tokens = torch.randint(3, a.vocab, (b, l), generator=gen, dtype=torch.int64)
    lang_tokens[:, 0] = 2  # <bos>
    lang_masks = torch.ones(b, l, dtype=torch.uint8)
    if b >= 2:
        nv = a.valid_tokens_1 if a.valid_tokens_1 is not None else max(1, l - 3)
        lang_tokens[1, nv:] = 0
        lang_masks[1, nv:] = 0
    state = torch.randn(b, a.state_dim, generator=gen, dtype=torch.float32)
    noise = torch.randn(b, a.chunk, a.action_dim, generator=gen, dtype=torch.float32)
    return {
        "inputs.images": images,
        "inputs.image_masks": image_masks,
        "inputs.lang_tokens": lang_tokens,
        "inputs.lang_masks": lang_masks,
        "inputs.state": state,
        "inputs.noise": noise,
    }


def model_args(inp):
    """(images list NCHW f32, img_masks list bool [B], lang_tokens, lang_masks bool, state)."""
    imgs = inp["inputs.images"]
    images = [u8_to_model_float(imgs[:, c]) for c in range(imgs.shape[1])]
    img_masks = [inp["inputs.image_masks"][:, c].bool() for c in range(imgs.shape[1])]
    return images, img_masks, inp["inputs.lang_tokens"], inp["inputs.lang_masks"].bool(), inp["inputs.state"]


# --------------------------------------------------------------------------------------------
# capture


def u8(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.uint8).contiguous()


@torch.no_grad()
def capture(policy: PI0Policy, inp: dict, a, gen: torch.Generator) -> dict[str, torch.Tensor]:
    model = policy.model
    pwe = model.paligemma_with_expert
    lm = pwe.paligemma.model.language_model
    expert = pwe.gemma_expert.model
    vt = pwe.paligemma.model.vision_tower
    out: dict[str, torch.Tensor] = {}

    images, img_masks, lang_tokens, lang_masks, state = model_args(inp)
    noise = inp["inputs.noise"]

    # ---- reference: LeRobot's own model-level sample_actions with fixed noise
    actions_ref = model.sample_actions(
        images, img_masks, lang_tokens, lang_masks, state, noise=noise.clone(), num_steps=a.steps
    )

    # ---- vision
    for c, img in enumerate(images):
        vo = vt(img, output_hidden_states=True)
        feats = vo.last_hidden_state  # after post_layernorm
        out[f"vision.features.{c}"] = feats
        if not a.no_vision_layers:
            out[f"vision.embeddings.{c}"] = vo.hidden_states[0]
            for li in range(a.vision_layers):
                # hidden_states[li + 1] = output of encoder layer li (before post_layernorm)
                out[f"vision.layer.{c}.{li}"] = vo.hidden_states[li + 1]
        tok = pwe.embed_image(img)
        proj = pwe.paligemma.model.multi_modal_projector(feats)
        assert torch.equal(tok, proj), "embed_image != projector(post_layernorm(siglip))"
        out[f"vision.tokens.{c}"] = tok
    out["text.embs"] = pwe.embed_language_tokens(lang_tokens)

    # ---- prefix
    prefix_embs, prefix_pad_masks, prefix_att_masks = model.embed_prefix(images, img_masks, lang_tokens, lang_masks)
    n_img = sum(out[f"vision.tokens.{c}"].shape[1] for c in range(len(images)))
    assert torch.equal(prefix_embs[:, n_img:], out["text.embs"])
    out["prefix.embs"] = prefix_embs
    out["prefix.pad_masks"] = u8(prefix_pad_masks)
    out["prefix.att_masks"] = u8(prefix_att_masks)

    prefix_att_2d = make_att_2d_masks(prefix_pad_masks, prefix_att_masks)
    prefix_position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
    out["prefix.position_ids"] = prefix_position_ids.to(torch.int64)
    prefix_att_4d = prepare_attention_masks_4d(prefix_att_2d)
    lm.config._attn_implementation = "eager"  # noqa: SLF001  (as sample_actions does)

    hidden: dict[int, torch.Tensor] = {}
    hooks = [
        layer.register_forward_hook(lambda _m, _i, o, li=li: hidden.__setitem__(li, o.detach().clone()))
        for li, layer in enumerate(lm.layers)
    ]
    (prefix_final, _), past_key_values = pwe.forward(
        attention_mask=prefix_att_4d,
        position_ids=prefix_position_ids,
        past_key_values=None,
        inputs_embeds=[prefix_embs, None],
        use_cache=True,
    )
    for h in hooks:
        h.remove()
    for li in range(a.layers):
        out[f"prefix.hidden.{li}"] = hidden[li]
    out["prefix.final"] = prefix_final
    for li in range(a.layers):
        layer_cache = past_key_values.layers[li]
        out[f"prefix.kv.{li}.key"] = layer_cache.keys.clone()  # [B, kv_heads, S, head_dim], post-RoPE
        out[f"prefix.kv.{li}.value"] = layer_cache.values.clone()

    # ---- Euler loop, replicated step by step with LeRobot's own denoise_step
    # (identical to lerobot.policies.common.flow_matching.euler_integrate without RTC)
    bsize = state.shape[0]
    dt = -1.0 / a.steps
    x_t = noise.clone()
    xs, ts, vs, sembs, tembs = [], [], [], [], []
    ehidden: dict[int, list] = {li: [] for li in range(a.layers)}
    ehooks = [
        layer.register_forward_hook(lambda _m, _i, o, li=li: ehidden[li].append(o.detach().clone()))
        for li, layer in enumerate(expert.layers)
    ]
    suffix_pos = None
    for step in range(a.steps):
        time = 1.0 + step * dt
        time_tensor = torch.tensor(time, dtype=torch.float32).expand(bsize)
        semb, spad, satt, _ = model.embed_suffix(state, x_t, time_tensor)
        temb = create_sinusoidal_pos_embedding(
            time_tensor, model.action_in_proj.out_features, model.config.min_period, model.config.max_period,
            device=time_tensor.device,
        ).type(torch.float32)
        v_t = model.denoise_step(
            state=state,
            prefix_pad_masks=prefix_pad_masks,
            past_key_values=past_key_values,
            x_t=x_t,
            timestep=time_tensor,
        )
        if suffix_pos is None:
            suffix_pos = torch.sum(prefix_pad_masks, dim=-1)[:, None] + torch.cumsum(spad, dim=1) - 1
            out["suffix.pad_masks"] = u8(spad)
            out["suffix.att_masks"] = u8(satt)
            out["suffix.position_ids"] = suffix_pos.to(torch.int64)
            pre2d = prefix_pad_masks[:, None, :].expand(bsize, spad.shape[1], prefix_pad_masks.shape[1])
            out["suffix.att_2d"] = u8(torch.cat([pre2d, make_att_2d_masks(spad, satt)], dim=2))
        xs.append(x_t.clone())
        ts.append(time_tensor[0].clone())
        vs.append(v_t.clone())
        sembs.append(semb.clone())
        tembs.append(temb.clone())
        x_t = x_t + dt * v_t
    for h in ehooks:
        h.remove()
    max_diff = (x_t - actions_ref).abs().max().item()
    assert max_diff <= 1e-6, f"step-by-step replication differs from sample_actions by {max_diff}"
    print(f"replication vs sample_actions: max |diff| = {max_diff:.3e} (bit-equal: {torch.equal(x_t, actions_ref)})")

    out["steps.x_t"] = torch.stack(xs)
    out["steps.t"] = torch.stack(ts)
    out["steps.v_t"] = torch.stack(vs)
    out["steps.suffix_embs"] = torch.stack(sembs)
    out["steps.time_emb"] = torch.stack(tembs)
    for li in range(a.layers):
        assert len(ehidden[li]) == a.steps
        out[f"steps.expert_hidden.{li}"] = torch.stack(ehidden[li])
    out["actions"] = actions_ref

    # ---- joint (no KV cache) forward velocity at step 0, for information
    # ---- training loss (LeRobot PI0Pytorch.forward, joint prefix+suffix pass)
    actions_tgt = torch.randn(bsize, a.chunk, a.action_dim, generator=gen, dtype=torch.float32)
    loss_noise = torch.randn(bsize, a.chunk, a.action_dim, generator=gen, dtype=torch.float32)
    torch.manual_seed(a.seed + 1000)
    loss_time = model.sample_time(bsize, torch.device("cpu"))
    losses = model.forward(images, img_masks, lang_tokens, lang_masks, state, actions_tgt, loss_noise, loss_time)
    out["loss.actions"] = actions_tgt
    out["loss.noise"] = loss_noise
    out["loss.time"] = loss_time.to(torch.float32)
    out["loss.losses"] = losses

    # joint forward with the sampling inputs at t = 1 (x_t = noise): u_t = noise - actions, so
    # v_joint = noise - actions0 - sqrt(losses) is not recoverable; compute v directly instead.
    out["joint.v_t0"] = joint_velocity(model, images, img_masks, lang_tokens, lang_masks, state, noise, 1.0)
    jd = (out["joint.v_t0"] - out["steps.v_t"][0]).abs()
    print(f"joint-forward vs KV-cache v_t at step 0: max |diff| = {jd.max().item():.3e}")
    return {k: v.contiguous() for k, v in out.items()}


@torch.no_grad()
def joint_velocity(model, images, img_masks, lang_tokens, lang_masks, state, x_t, t) -> torch.Tensor:
    """v_t from LeRobot's joint prefix+suffix forward (the training path), without KV cache."""
    bsize = state.shape[0]
    time = torch.full((bsize,), t, dtype=torch.float32)
    prefix_embs, prefix_pad, prefix_att = model.embed_prefix(images, img_masks, lang_tokens, lang_masks)
    suffix_embs, suffix_pad, suffix_att, adarms = model.embed_suffix(state, x_t, time)
    pad = torch.cat([prefix_pad, suffix_pad], dim=1)
    att = torch.cat([prefix_att, suffix_att], dim=1)
    att4 = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    pos = torch.cumsum(pad, dim=1) - 1
    (_, suffix_out), _ = model.paligemma_with_expert.forward(
        attention_mask=att4,
        position_ids=pos,
        past_key_values=None,
        inputs_embeds=[prefix_embs, suffix_embs],
        use_cache=False,
        adarms_cond=[None, adarms],
    )
    return model.action_out_proj(suffix_out[:, -model.config.chunk_size :].to(torch.float32))


# --------------------------------------------------------------------------------------------
# preprocessing fixture


@torch.no_grad()
def preprocess_fixture(policy: PI0Policy, gen: torch.Generator, sizes) -> dict[str, torch.Tensor]:
    """LeRobot's PI0Policy._preprocess_images on raw HWC uint8 images of odd sizes.

    LeRobot datasets deliver float32 CHW images in [0, 1] (= u8 / 255); _preprocess_images then does
    resize_with_pad_torch (bilinear, align_corners=False, clamp [0, 1], centre zero pad) and * 2 - 1.
    """
    out = {}
    key = next(iter(policy.config.image_features))
    for i, (h, w) in enumerate(sizes):
        raw = make_image_u8(gen, h, w)
        chw01 = raw.permute(2, 0, 1).to(torch.float32) / 255.0
        imgs, _masks = policy._preprocess_images({key: chw01[None]})  # noqa: SLF001
        out[f"raw.{i}"] = raw.contiguous()
        out[f"out.{i}"] = imgs[0][0].contiguous()
    return out


# --------------------------------------------------------------------------------------------


def main(argv=None):
    a = parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(a.seed)
    a.out.mkdir(parents=True, exist_ok=True)

    pi0_sizes.install(sizes_from_args(a))
    config = build_config(a)
    policy = PI0Policy(config)
    policy.eval()
    gen = torch.Generator().manual_seed(a.seed)
    perturb_params(policy, gen)

    embed_key = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    if a.published_layout:
        # In LeRobot 0.6.1 a freshly built PI0 has *untied* embed_tokens / lm_head (the wrapper classes
        # replace .model after HF tied the weights), so save_pretrained writes both.  Published
        # checkpoints only carry lm_head.weight; emulate that: use one matrix for both, drop embed_tokens.
        pg = policy.model.paligemma_with_expert.paligemma
        with torch.no_grad():
            pg.lm_head.weight.copy_(pg.model.language_model.embed_tokens.weight)
    policy.save_pretrained(a.out)
    if a.published_layout:
        sd = load_file(str(a.out / "model.safetensors"))
        del sd[embed_key]
        save_file(sd, str(a.out / "model.safetensors"))
    (a.out / "atvla.json").write_text(json.dumps(atvla_json(a), indent=2) + "\n")

    inp_gen = torch.Generator().manual_seed(a.seed * 7919 + 17)
    inputs = make_inputs(a, inp_gen)
    golden = dict(inputs)
    golden.update(capture(policy, inputs, a, inp_gen))

    if not a.no_reload_check:
        reloaded = PI0Policy.from_pretrained(str(a.out), local_files_only=True)
        reloaded.eval()
        images, img_masks, lt, lm_, st = model_args(inputs)
        with torch.no_grad():
            act2 = reloaded.model.sample_actions(images, img_masks, lt, lm_, st, noise=inputs["inputs.noise"].clone())
        assert torch.equal(act2, golden["actions"]), "from_pretrained round trip is not bit-identical"
        print("from_pretrained round trip: bit-identical actions")

    # one metadata key only: safetensors writes the metadata map in hash order (not reproducible)
    args_meta = {k: v for k, v in vars(a).items() if k != "out"}
    save_file(golden, str(a.out / "golden.safetensors"),
              metadata={"info": json.dumps({"generator": "scripts/golden/gen_pi0_fixtures.py", "lerobot": "0.6.1",
                                            "args": args_meta}, sort_keys=True, default=str)})
    if not a.no_preprocess:
        sizes = [tuple(int(x) for x in hw.split("x")) for hw in a.preprocess_sizes.split(",")]
        pre = preprocess_fixture(policy, torch.Generator().manual_seed(a.seed + 99), sizes)
        save_file(pre, str(a.out / "preprocess.safetensors"),
                  metadata={"info": "lerobot.policies.pi0.modeling_pi0.PI0Policy._preprocess_images on "
                                    "raw_u8.permute(2,0,1).float()/255 (resize_with_pad_torch, bilinear, "
                                    "align_corners=False, clamp [0,1], centre pad 0, then *2-1)"})

    keys = load_file(str(a.out / "model.safetensors")).keys()
    print(f"model.safetensors: {len(keys)} tensors; "
          f"paligemma.lm_head={'model.paligemma_with_expert.paligemma.lm_head.weight' in keys} "
          f"embed_tokens={'model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight' in keys} "
          f"gemma_expert.lm_head={'model.paligemma_with_expert.gemma_expert.lm_head.weight' in keys}")
    for k, v in sorted(golden.items()):
        print(f"  {k:32s} {str(v.dtype):14s} {list(v.shape)}")


if __name__ == "__main__":
    main()
