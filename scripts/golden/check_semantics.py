#!/usr/bin/env python
"""Independent from-scratch pi0 forward (plain torch ops, no LeRobot / transformers modules) that
re-derives every tensor in a golden fixture from model.safetensors + atvla.json + inputs.*.

It documents, as executable code, the semantics listed in README.md, and checks that they are
complete: every golden tensor must be reproduced to a small tolerance (only valid positions are
compared where padding makes the others implementation-defined).

  python scripts/golden/check_semantics.py crates/atvla/tests/fixtures/pi0/cam3_h50
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from safetensors.torch import load_file

BIG_NEG = -2.3819763e38
P = "model.paligemma_with_expert."
V = P + "paligemma.model.vision_tower.vision_model."
L = P + "paligemma.model.language_model."
E = P + "gemma_expert.model."


def gelu_tanh(x):
    return F.gelu(x, approximate="tanh")


def rms(x, w, eps):
    var = x.pow(2).mean(-1, keepdim=True)
    return x * torch.rsqrt(var + eps) * (1.0 + w)


def linear(x, w, b=None):
    return F.linear(x, w, b)


def siglip(W, cfg, img):
    """img: [B, 3, H, W] float in [-1, 1] -> (embeddings, per-layer outputs, features)."""
    vc = cfg["vision"]
    x = F.conv2d(img, W[V + "embeddings.patch_embedding.weight"], W[V + "embeddings.patch_embedding.bias"],
                 stride=vc["patch_size"])
    x = x.flatten(2).transpose(1, 2)
    x = x + W[V + "embeddings.position_embedding.weight"][None]
    emb = x
    b, n, d = x.shape
    nh = vc["num_heads"]
    hd = d // nh
    layers = []
    for i in range(vc["num_layers"]):
        p = V + f"encoder.layers.{i}."
        h = F.layer_norm(x, (d,), W[p + "layer_norm1.weight"], W[p + "layer_norm1.bias"], vc["layer_norm_eps"])
        q = linear(h, W[p + "self_attn.q_proj.weight"], W[p + "self_attn.q_proj.bias"]).view(b, n, nh, hd).transpose(1, 2)
        k = linear(h, W[p + "self_attn.k_proj.weight"], W[p + "self_attn.k_proj.bias"]).view(b, n, nh, hd).transpose(1, 2)
        v = linear(h, W[p + "self_attn.v_proj.weight"], W[p + "self_attn.v_proj.bias"]).view(b, n, nh, hd).transpose(1, 2)
        a = torch.softmax((q @ k.transpose(-1, -2)) * hd**-0.5, dim=-1) @ v
        a = a.transpose(1, 2).reshape(b, n, d)
        x = x + linear(a, W[p + "self_attn.out_proj.weight"], W[p + "self_attn.out_proj.bias"])
        h = F.layer_norm(x, (d,), W[p + "layer_norm2.weight"], W[p + "layer_norm2.bias"], vc["layer_norm_eps"])
        x = x + linear(gelu_tanh(linear(h, W[p + "mlp.fc1.weight"], W[p + "mlp.fc1.bias"])),
                       W[p + "mlp.fc2.weight"], W[p + "mlp.fc2.bias"])
        layers.append(x)
    feats = F.layer_norm(x, (d,), W[V + "post_layernorm.weight"], W[V + "post_layernorm.bias"], vc["layer_norm_eps"])
    return emb, layers, feats


def rope(x, pos, theta=10000.0):
    """x: [B, heads, S, hd]; pos: [B, S] int. Half-split rotate_half RoPE, f32."""
    hd = x.shape[-1]
    inv = 1.0 / (theta ** (torch.arange(0, hd, 2, dtype=torch.int64).float() / hd))
    fr = pos.float()[:, :, None] * inv[None, None, :]
    emb = torch.cat([fr, fr], -1)
    cos, sin = emb.cos()[:, None], emb.sin()[:, None]
    x1, x2 = x[..., : hd // 2], x[..., hd // 2:]
    return x * cos + torch.cat([-x2, x1], -1) * sin


def qkv(W, pre, h, cfg_s):
    b, s, _ = h.shape
    nh, nk, hd = cfg_s["num_heads"], cfg_s["num_kv_heads"], cfg_s["head_dim"]
    q = linear(h, W[pre + "self_attn.q_proj.weight"]).view(b, s, nh, hd).transpose(1, 2)
    k = linear(h, W[pre + "self_attn.k_proj.weight"]).view(b, s, nk, hd).transpose(1, 2)
    v = linear(h, W[pre + "self_attn.v_proj.weight"]).view(b, s, nk, hd).transpose(1, 2)
    return q, k, v


def attend(q, k, v, mask_bool):
    """q [B,N,Sq,hd], k/v [B,K,Sk,hd], mask [B,Sq,Sk] bool -> [B,Sq,N*hd]."""
    n, kh, hd = q.shape[1], k.shape[1], q.shape[-1]
    k = k.repeat_interleave(n // kh, dim=1)
    v = v.repeat_interleave(n // kh, dim=1)
    logits = (q @ k.transpose(-1, -2)) * hd**-0.5
    logits = logits + torch.where(mask_bool[:, None], 0.0, BIG_NEG)
    a = torch.softmax(logits.float(), dim=-1) @ v
    return a.transpose(1, 2).reshape(q.shape[0], q.shape[2], n * hd)


def block_tail(W, pre, x, a, eps):
    x = x + linear(a, W[pre + "self_attn.o_proj.weight"])
    h = rms(x, W[pre + "post_attention_layernorm.weight"], eps)
    return x + linear(gelu_tanh(linear(h, W[pre + "mlp.gate_proj.weight"])) * linear(h, W[pre + "mlp.up_proj.weight"]),
                      W[pre + "mlp.down_proj.weight"])


def make_2d(pad, ar):
    c = torch.cumsum(ar.long(), 1)
    return (c[:, None, :] <= c[:, :, None]) & (pad[:, None, :] & pad[:, :, None])


def sincos(t, dim, min_p=4e-3, max_p=4.0):
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64)
    period = min_p * (max_p / min_p) ** frac
    arg = (1.0 / period * 2 * math.pi)[None, :] * t.double()[:, None]
    return torch.cat([arg.sin(), arg.cos()], 1).float()


def suffix_embed(W, cfg, state, x_t, t):
    h = x_t.shape[1]
    s = linear(state, W["model.state_proj.weight"], W["model.state_proj.bias"])[:, None]
    a = linear(x_t, W["model.action_in_proj.weight"], W["model.action_in_proj.bias"])
    te = sincos(t, a.shape[-1])[:, None].expand_as(a)
    at = torch.cat([a, te], 2)
    at = linear(F.silu(linear(at, W["model.action_time_mlp_in.weight"], W["model.action_time_mlp_in.bias"])),
                W["model.action_time_mlp_out.weight"], W["model.action_time_mlp_out.bias"])
    b = state.shape[0]
    pad = torch.ones(b, 1 + h, dtype=torch.bool)
    ar = torch.tensor([1, 1] + [0] * (h - 1), dtype=torch.bool)[None].expand(b, -1)
    return torch.cat([s, at], 1), pad, ar, te[:, 0]


def main(fixture: str):
    fx = Path(fixture)
    cfg = json.loads((fx / "atvla.json").read_text())
    W = load_file(str(fx / "model.safetensors"))
    G = load_file(str(fx / "golden.safetensors"))
    lc, ec = cfg["llm"], cfg["expert"]
    eps = lc["rms_norm_eps"]
    torch.set_num_threads(2)
    worst = {}

    def cmp(name, ours, mask=None, tol=2e-5, ref_fn=None):
        ref = G[name] if ref_fn is None else ref_fn(G[name])
        d = (ours.float() - ref.float()).abs()
        if mask is not None:
            d = d[mask]
        m = d.max().item() if d.numel() else 0.0
        worst[name] = m
        flag = "OK " if m <= tol else "BAD"
        print(f"{flag} {name:28s} max|diff| {m:.3e}")

    imgs = G["inputs.images"]
    b, ncam = imgs.shape[:2]
    with torch.no_grad():
        toks = []
        for c in range(ncam):
            x = (imgs[:, c].permute(0, 3, 1, 2).to(torch.float32) / 255.0) * 2.0 - 1.0
            emb, layers, feats = siglip(W, cfg, x)
            if f"vision.embeddings.{c}" in G:
                cmp(f"vision.embeddings.{c}", emb)
                for i, y in enumerate(layers):
                    cmp(f"vision.layer.{c}.{i}", y)
            cmp(f"vision.features.{c}", feats)
            t = linear(feats, W[P + "paligemma.model.multi_modal_projector.linear.weight"],
                       W[P + "paligemma.model.multi_modal_projector.linear.bias"])
            cmp(f"vision.tokens.{c}", t)
            toks.append(t)
        emb_w = W.get(L + "embed_tokens.weight", W.get(P + "paligemma.lm_head.weight"))
        text = emb_w[G["inputs.lang_tokens"]] * torch.tensor(math.sqrt(lc["width"]), dtype=torch.float32)
        cmp("text.embs", text, tol=0.0)
        n_img = toks[0].shape[1]
        prefix = torch.cat(toks + [text], 1)
        cmp("prefix.embs", prefix)
        img_m = G["inputs.image_masks"].bool()
        pad = torch.cat([img_m[:, c:c + 1].expand(b, n_img) for c in range(ncam)] + [G["inputs.lang_masks"].bool()], 1)
        ar = torch.zeros_like(pad)
        assert torch.equal(pad.to(torch.uint8), G["prefix.pad_masks"])
        assert torch.equal(ar.to(torch.uint8), G["prefix.att_masks"])
        pos = torch.cumsum(pad.long(), 1) - 1
        assert torch.equal(pos, G["prefix.position_ids"])
        m2 = make_2d(pad, ar)
        valid = pad  # compare only valid prefix positions

        x = prefix
        kv = []
        for i in range(lc["depth"]):
            pre = L + f"layers.{i}."
            h = rms(x, W[pre + "input_layernorm.weight"], eps)
            q, k, v = qkv(W, pre, h, lc)
            q, k = rope(q, pos), rope(k, pos)
            kv.append((k, v))
            # golden K/V are [B, K, S, hd]; compare as [B, S, K, hd] masked by the valid [B, S] positions
            tr = lambda r: r.transpose(1, 2)  # noqa: E731
            cmp(f"prefix.kv.{i}.key", k.transpose(1, 2), mask=valid, ref_fn=tr)
            cmp(f"prefix.kv.{i}.value", v.transpose(1, 2), mask=valid, ref_fn=tr)
            x = block_tail(W, pre, x, attend(q, k, v, m2), eps)
            cmp(f"prefix.hidden.{i}", x, mask=valid)
        cmp("prefix.final", rms(x, W[L + "norm.weight"], eps), mask=valid)

        # --- Euler loop with the KV cache
        state, x_t = G["inputs.state"], G["inputs.noise"].clone()
        nsteps = cfg["num_steps"]
        dt = -1.0 / nsteps
        hzn = x_t.shape[1]
        v_all = []
        for step in range(nsteps):
            t = torch.full((b,), 1.0 + step * dt, dtype=torch.float32)
            s, spad, sar, te = suffix_embed(W, cfg, state, x_t, t)
            spos = pad.long().sum(-1, keepdim=True) + torch.cumsum(spad.long(), 1) - 1
            smask = torch.cat([pad[:, None, :].expand(b, s.shape[1], pad.shape[1]), make_2d(spad, sar)], 2)
            y = s
            for i in range(ec["depth"]):
                pre = E + f"layers.{i}."
                h = rms(y, W[pre + "input_layernorm.weight"], eps)
                q, k, v = qkv(W, pre, h, ec)
                q, k = rope(q, spos), rope(k, spos)
                k = torch.cat([kv[i][0], k], 2)
                v = torch.cat([kv[i][1], v], 2)
                y = block_tail(W, pre, y, attend(q, k, v, smask), eps)
            y = rms(y, W[E + "norm.weight"], eps)
            vt = linear(y[:, -hzn:], W["model.action_out_proj.weight"], W["model.action_out_proj.bias"])
            v_all.append(vt)
            x_t = x_t + dt * vt
        cmp("steps.v_t", torch.stack(v_all))
        cmp("actions", x_t)
        tt = G["steps.t"]
        te_all = torch.stack([sincos(tt[k].expand(b), ec["width"]) for k in range(nsteps)])
        cmp("steps.time_emb", te_all, tol=0.0)

        # --- training loss: one joint forward over [prefix, suffix]
        time = G["loss.time"]
        noise, actions = G["loss.noise"], G["loss.actions"]
        xt = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
        ut = noise - actions
        s, spad, sar, _ = suffix_embed(W, cfg, state, xt, time)
        jpad = torch.cat([pad, spad], 1)
        jar = torch.cat([ar, sar], 1)
        jm = make_2d(jpad, jar)
        jpos = torch.cumsum(jpad.long(), 1) - 1
        xs = [prefix, s]
        np_ = prefix.shape[1]
        for i in range(lc["depth"]):
            qs, ks, vs = [], [], []
            for which, (base, c) in enumerate([(L, lc), (E, ec)]):
                pre = base + f"layers.{i}."
                h = rms(xs[which], W[pre + "input_layernorm.weight"], eps)
                q, k, v = qkv(W, pre, h, c)
                qs.append(q), ks.append(k), vs.append(v)
            q, k, v = torch.cat(qs, 2), torch.cat(ks, 2), torch.cat(vs, 2)
            q, k = rope(q, jpos), rope(k, jpos)
            a = attend(q, k, v, jm)
            xs = [block_tail(W, L + f"layers.{i}.", xs[0], a[:, :np_], eps),
                  block_tail(W, E + f"layers.{i}.", xs[1], a[:, np_:], eps)]
        y = rms(xs[1], W[E + "norm.weight"], eps)
        vt = linear(y[:, -hzn:], W["model.action_out_proj.weight"], W["model.action_out_proj.bias"])
        cmp("loss.losses", (ut - vt) ** 2)

    bad = {k: v for k, v in worst.items() if v > (0.0 if k in ("text.embs", "steps.time_emb") else 2e-5)}
    print("ALL OK" if not bad else f"MISMATCH: {sorted(bad)}")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
