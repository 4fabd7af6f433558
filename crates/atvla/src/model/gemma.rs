//! Gemma layers and π0's joint two-stream attention (openpi `src/openpi/models/gemma.py`,
//! `Module.__call__` over a list of optional expert inputs; LeRobot
//! `PaliGemmaWithExpertModel.forward` in `src/lerobot/policies/pi0/modeling_pi0.py`).
//!
//! In every layer each stream (backbone prefix, width 2048; action expert suffix, width 1024)
//! applies its own RMSNorm and Q/K/V into the shared head space; the streams' Q, K, V are joined
//! along the sequence, one RoPE and one masked softmax run over all keys, and each stream's part
//! of the output goes through its own o_proj, residual, RMSNorm, MLP and residual.

use candle_core::{DType, Tensor};

use crate::config::GemmaConfig;
use crate::error::Result;
use crate::model::params::Params;
use crate::nn::gemm::input_dtype;
use crate::nn::rope::apply_rope;
use crate::nn::{act, attention, AttentionOptions, Kernels, KvBlock, Linear};

#[derive(Clone)]
pub struct GemmaLayer {
    /// `[W_q; W_k; W_v]` and `[W_gate; W_up]` stacked along the output axis. `q`/`k`/`v` and
    /// `gate`/`up` are row blocks of these (same storage), so one product per group replaces
    /// three or two: fewer, wider matrix products run faster, most of all for the action expert's
    /// 51-row inputs. Used whenever those layers carry no LoRA adapter.
    pub qkv: Option<Linear>,
    pub gate_up: Option<Linear>,
    pub input_norm: Tensor,
    pub post_attn_norm: Tensor,
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub gate: Linear,
    pub up: Linear,
    pub down: Linear,
}

/// One Gemma stack without its embedder.
pub struct GemmaStream {
    pub cfg: GemmaConfig,
    pub layers: Vec<GemmaLayer>,
    pub final_norm: Tensor,
}

impl GemmaLayer {
    /// Reads one decoder layer (`self_attn.{q,k,v,o}_proj`, `mlp.{gate,up,down}_proj`, the two
    /// norms) under `p`. Matrices in `dtype`, norm scales in f32 (as LeRobot/openpi keep them).
    pub fn load(p: &Params, cfg: &GemmaConfig, dtype: DType) -> Result<Self> {
        let qd = cfg.num_heads * cfg.head_dim;
        let kvd = cfg.num_kv_heads * cfg.head_dim;
        let (w, m) = (cfg.width, cfg.mlp_dim);
        let attn = p.pp("self_attn");
        let mlp = p.pp("mlp");
        Ok(Self {
            q: attn.pp("q_proj").linear_no_bias(qd, w, dtype)?,
            k: attn.pp("k_proj").linear_no_bias(kvd, w, dtype)?,
            v: attn.pp("v_proj").linear_no_bias(kvd, w, dtype)?,
            o: attn.pp("o_proj").linear_no_bias(w, qd, dtype)?,
            gate: mlp.pp("gate_proj").linear_no_bias(m, w, dtype)?,
            up: mlp.pp("up_proj").linear_no_bias(m, w, dtype)?,
            down: mlp.pp("down_proj").linear_no_bias(w, m, dtype)?,
            input_norm: p.pp("input_layernorm").get("weight", &[w], DType::F32)?,
            post_attn_norm: p
                .pp("post_attention_layernorm")
                .get("weight", &[w], DType::F32)?,
            qkv: None,
            gate_up: None,
        })
    }

    /// Stacks `[W_q; W_k; W_v]` and `[W_gate; W_up]` and makes the separate matrices views of
    /// the stacks (no second copy).
    pub fn stack_projections(&mut self) -> Result<()> {
        let (qkv, parts) = stack(&[&self.q.weight, &self.k.weight, &self.v.weight])?;
        let [q, k, v]: [Tensor; 3] = parts
            .try_into()
            .map_err(|_| crate::error::Error::internal("qkv split"))?;
        let (gate_up, parts) = stack(&[&self.gate.weight, &self.up.weight])?;
        let [gate, up]: [Tensor; 2] = parts
            .try_into()
            .map_err(|_| crate::error::Error::internal("gate/up split"))?;
        (self.q.weight, self.k.weight, self.v.weight) = (q, k, v);
        (self.gate.weight, self.up.weight) = (gate, up);
        self.qkv = Some(Linear::new(qkv, None));
        self.gate_up = Some(Linear::new(gate_up, None));
        Ok(())
    }

    /// Packs the matrices the inference forward multiplies by ([`Linear::pack`]): the stacks
    /// where present (not their row blocks too: each pack is a copy), `o` and `down`.
    pub fn pack_weights(&mut self) -> Result<()> {
        match self.qkv.as_mut() {
            Some(l) => l.pack()?,
            None => {
                self.q.pack()?;
                self.k.pack()?;
                self.v.pack()?;
            }
        }
        match self.gate_up.as_mut() {
            Some(l) => l.pack()?,
            None => {
                self.gate.pack()?;
                self.up.pack()?;
            }
        }
        self.o.pack()?;
        Ok(self.down.pack()?)
    }
}

impl GemmaStream {
    /// Reads `layers.{i}.…` and `norm.weight` under `p` (a `GemmaModel` without its embedder).
    pub fn load(p: &Params, cfg: &GemmaConfig, dtype: DType) -> Result<Self> {
        let layers = (0..cfg.depth)
            .map(|i| GemmaLayer::load(&p.pp("layers").pp(i), cfg, dtype))
            .collect::<Result<Vec<_>>>()?;
        let final_norm = p.pp("norm").get("weight", &[cfg.width], DType::F32)?;
        Ok(Self {
            cfg: cfg.clone(),
            layers,
            final_norm,
        })
    }

    /// See [`GemmaLayer::stack_projections`]; done once after loading real weights.
    pub fn stack_projections(&mut self) -> Result<()> {
        self.layers
            .iter_mut()
            .try_for_each(GemmaLayer::stack_projections)
    }

    /// See [`GemmaLayer::pack_weights`]; done once after [`Self::stack_projections`].
    pub fn pack_weights(&mut self) -> Result<()> {
        self.layers
            .iter_mut()
            .try_for_each(GemmaLayer::pack_weights)
    }

    /// The stack's final RMSNorm.
    pub fn final_norm(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        Ok(kernels.gemma_rms_norm(x, &self.final_norm, self.cfg.rms_norm_eps)?)
    }
}

/// Stacks matrices along their output axis and returns the stack and its row blocks (views).
fn stack(parts: &[&Tensor]) -> Result<(Tensor, Vec<Tensor>)> {
    let all = Tensor::cat(parts, 0)?;
    let mut views = Vec::with_capacity(parts.len());
    let mut off = 0;
    for p in parts {
        let n = p.dim(0)?;
        views.push(all.narrow(0, off, n)?);
        off += n;
    }
    Ok((all, views))
}

impl GemmaLayer {
    fn fused_qkv(&self) -> Option<&Linear> {
        let plain = self.q.lora.is_none() && self.k.lora.is_none() && self.v.lora.is_none();
        self.qkv.as_ref().filter(|_| plain)
    }
    fn fused_gate_up(&self) -> Option<&Linear> {
        let plain = self.gate.lora.is_none() && self.up.lora.is_none();
        self.gate_up.as_ref().filter(|_| plain)
    }

    /// `down(gelu(gate(h)) ⊙ up(h))`.
    fn mlp(&self, h: &Tensor) -> Result<Tensor> {
        let inner = match self.fused_gate_up() {
            // One pass over the stacked product `[gate(h), up(h)]`.
            Some(l) => act::gelu_tanh_gated(&l.forward(h)?)?,
            None => (act::gelu_tanh(&self.gate.forward(h)?)? * self.up.forward(h)?)?,
        };
        Ok(self.down.forward(&inner)?)
    }
}

/// One stream's tokens entering a joint layer.
pub struct StreamIn<'a> {
    pub layer: &'a GemmaLayer,
    pub cfg: &'a GemmaConfig,
    /// `[Bq, S_i, width_i]`
    pub x: &'a Tensor,
}

pub struct JointOut {
    /// Per stream, `[Bq, S_i, width_i]`.
    pub xs: Vec<Tensor>,
    /// Keys/values of this call's tokens (all streams, in order), post-RoPE.
    pub kv: KvBlock,
    pub probs: Option<Tensor>,
}

/// Everything one joint layer call shares across its streams.
pub struct LayerContext<'a> {
    /// RoPE tables `[Bq, S, head_dim]` of the call's tokens.
    pub cos: &'a Tensor,
    pub sin: &'a Tensor,
    /// Additive mask `[Bq, 1, S, S_past + S]`.
    pub mask: &'a Tensor,
    /// Query batches per cache batch.
    pub groups: usize,
    /// Return the attention probabilities.
    pub probs: bool,
    pub kernels: Kernels,
}

/// One stream's queries, keys and values, heads first: `[Bq, heads, S_i, head_dim]` each,
/// before RoPE. The stream applies its own input RMSNorm and Q/K/V (one stacked product when
/// it carries no adapter).
struct StreamQkv {
    /// The stream's tokens in this call, `S_i`.
    len: usize,
    q: Tensor,
    k: Tensor,
    v: Tensor,
}

/// The attention half's input of one stream: its RMSNorm, then Q/K/V into the shared
/// `(nh, nkv, hd)` head space.
fn stream_qkv(
    s: &StreamIn<'_>,
    kn: Kernels,
    nh: usize,
    nkv: usize,
    hd: usize,
) -> Result<StreamQkv> {
    let (b, t, _) = s.x.dims3()?;
    let h = kn.gemma_rms_norm(s.x, &s.layer.input_norm, s.cfg.rms_norm_eps)?;
    let h = h.to_dtype(input_dtype(&s.layer.q.weight))?;
    let heads_first = |y: Tensor, heads: usize| -> Result<Tensor> {
        Ok(y.contiguous()?
            .reshape((b, t, heads, hd))?
            .transpose(1, 2)?
            .contiguous()?)
    };
    let (q, k, v) = match s.layer.fused_qkv() {
        Some(l) => {
            let y = l.forward(&h)?;
            let (qd, kvd) = (nh * hd, nkv * hd);
            (
                y.narrow(2, 0, qd)?,
                y.narrow(2, qd, kvd)?,
                y.narrow(2, qd + kvd, kvd)?,
            )
        }
        None => (
            s.layer.q.forward(&h)?,
            s.layer.k.forward(&h)?,
            s.layer.v.forward(&h)?,
        ),
    };
    Ok(StreamQkv {
        len: t,
        q: heads_first(q, nh)?,
        k: heads_first(k, nkv)?,
        v: heads_first(v, nkv)?,
    })
}

/// The streams' parts joined along the sequence (a single stream as is, no copy).
fn cat_sequence(xs: &[Tensor]) -> Result<Tensor> {
    Ok(if xs.len() == 1 {
        xs[0].clone()
    } else {
        Tensor::cat(xs, 2)?
    })
}

/// The rest of one stream's layer after the shared attention: its part `attn` of the output
/// `[Bq, S_i, heads·head_dim]` through its own o_proj and residual, then RMSNorm, MLP and
/// residual.
fn stream_out(s: &StreamIn<'_>, attn: &Tensor, kn: Kernels) -> Result<Tensor> {
    let part = attn.to_dtype(input_dtype(&s.layer.o.weight))?;
    let attn = s.layer.o.forward(&part)?.to_dtype(s.x.dtype())?;
    let x = (s.x + attn)?;
    let h = kn.gemma_rms_norm(&x, &s.layer.post_attn_norm, s.cfg.rms_norm_eps)?;
    let h = h.to_dtype(input_dtype(&s.layer.up.weight))?;
    let ff = s.layer.mlp(&h)?;
    Ok((x + ff.to_dtype(s.x.dtype())?)?)
}

/// One joint-attention layer over the concatenation of `streams` (in order), optionally
/// attending to a cached block shared by `ctx.groups` query batches.
pub fn joint_layer(
    streams: &[StreamIn<'_>],
    ctx: &LayerContext<'_>,
    past: Option<&KvBlock>,
) -> Result<JointOut> {
    let kn = ctx.kernels;
    let cfg0 = streams[0].cfg;
    let (nh, nkv, hd) = (cfg0.num_heads, cfg0.num_kv_heads, cfg0.head_dim);
    let mut qs = Vec::with_capacity(streams.len());
    let mut ks = Vec::with_capacity(streams.len());
    let mut vs = Vec::with_capacity(streams.len());
    let mut lens = Vec::with_capacity(streams.len());
    for s in streams {
        let StreamQkv { len, q, k, v } = stream_qkv(s, kn, nh, nkv, hd)?;
        qs.push(q);
        ks.push(k);
        vs.push(v);
        lens.push(len);
    }
    let q = apply_rope(&cat_sequence(&qs)?, ctx.cos, ctx.sin)?;
    let k = apply_rope(&cat_sequence(&ks)?, ctx.cos, ctx.sin)?;
    let v = cat_sequence(&vs)?;
    let new = KvBlock { k, v };
    let scale = (hd as f64).powf(-0.5);
    let opts = AttentionOptions {
        groups: ctx.groups,
        scale,
        probs: ctx.probs,
        kernels: kn,
    };
    let a = attention(&q, &new, past, Some(ctx.mask), &opts)?;
    let mut xs = Vec::with_capacity(streams.len());
    let mut start = 0;
    for (s, &t) in streams.iter().zip(&lens) {
        let part = a.out.narrow(1, start, t)?;
        start += t;
        xs.push(stream_out(s, &part, kn)?);
    }
    Ok(JointOut {
        xs,
        kv: new,
        probs: a.probs,
    })
}
