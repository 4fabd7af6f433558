//! Gemma layers and π0's joint two-stream attention (π0 notes §4).
//!
//! In every layer each stream (backbone prefix, width 2048; action expert suffix, width 1024)
//! applies its own RMSNorm and Q/K/V into the shared head space; the streams' Q, K, V are joined
//! along the sequence, one RoPE and one masked softmax run over all keys, and each stream's part
//! of the output goes through its own o_proj, residual, RMSNorm, MLP and residual.

use candle_core::{DType, Device, Tensor};

use crate::config::GemmaConfig;
use crate::error::Result;
use crate::model::checkpoint::TensorSource;
use crate::nn::norm::gemma_rms_norm;
use crate::nn::rope::apply_rope;
use crate::nn::{act, attention, KvBlock, Linear};

pub struct GemmaLayer {
    /// `[W_q; W_k; W_v]` and `[W_gate; W_up]` stacked along the output axis. `q`/`k`/`v` and
    /// `gate`/`up` are row blocks of these (same storage), so one product per group replaces
    /// three or two: fewer, wider matrix products run faster, most of all for the action expert's
    /// 51-row inputs. Used whenever those layers carry no LoRA adapter.
    pub qkv: Option<Tensor>,
    pub gate_up: Option<Tensor>,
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

impl GemmaStream {
    /// Loads `{prefix}.layers.{i}.…` and `{prefix}.norm.weight`. Matrices in `dtype`, norms in f32
    /// (as LeRobot/openpi keep them).
    pub fn load(
        src: &dyn TensorSource,
        prefix: &str,
        cfg: &GemmaConfig,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        let qd = cfg.num_heads * cfg.head_dim;
        let kvd = cfg.num_kv_heads * cfg.head_dim;
        let w = cfg.width;
        let m = |name: String, out: usize, inp: usize| -> Result<Linear> {
            Ok(Linear::new(
                src.tensor(&name, &[out, inp], dtype, dev)?,
                None,
            ))
        };
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let l = format!("{prefix}.layers.{i}");
            let t = |name: String, out: usize| src.tensor(&name, &[out, w], dtype, dev);
            let (qkv, parts) = stack(&[
                t(format!("{l}.self_attn.q_proj.weight"), qd)?,
                t(format!("{l}.self_attn.k_proj.weight"), kvd)?,
                t(format!("{l}.self_attn.v_proj.weight"), kvd)?,
            ])?;
            let [q, k, v]: [Tensor; 3] = parts
                .try_into()
                .map_err(|_| crate::error::Error::internal("qkv split"))?;
            let (gate_up, parts) = stack(&[
                t(format!("{l}.mlp.gate_proj.weight"), cfg.mlp_dim)?,
                t(format!("{l}.mlp.up_proj.weight"), cfg.mlp_dim)?,
            ])?;
            let [gate, up]: [Tensor; 2] = parts
                .try_into()
                .map_err(|_| crate::error::Error::internal("gate/up split"))?;
            layers.push(GemmaLayer {
                input_norm: src.tensor(
                    &format!("{l}.input_layernorm.weight"),
                    &[w],
                    DType::F32,
                    dev,
                )?,
                post_attn_norm: src.tensor(
                    &format!("{l}.post_attention_layernorm.weight"),
                    &[w],
                    DType::F32,
                    dev,
                )?,
                qkv: Some(qkv),
                gate_up: Some(gate_up),
                q: Linear::new(q, None),
                k: Linear::new(k, None),
                v: Linear::new(v, None),
                o: m(format!("{l}.self_attn.o_proj.weight"), w, qd)?,
                gate: Linear::new(gate, None),
                up: Linear::new(up, None),
                down: m(format!("{l}.mlp.down_proj.weight"), w, cfg.mlp_dim)?,
            });
        }
        let final_norm = src.tensor(&format!("{prefix}.norm.weight"), &[w], DType::F32, dev)?;
        Ok(Self {
            cfg: cfg.clone(),
            layers,
            final_norm,
        })
    }

    pub fn final_norm(&self, x: &Tensor) -> Result<Tensor> {
        Ok(gemma_rms_norm(x, &self.final_norm, self.cfg.rms_norm_eps)?)
    }
}

/// Stacks matrices along their output axis and returns the stack and its row blocks (views).
fn stack(parts: &[Tensor]) -> Result<(Tensor, Vec<Tensor>)> {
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
    fn fused_qkv(&self) -> Option<&Tensor> {
        let plain = self.q.lora.is_none() && self.k.lora.is_none() && self.v.lora.is_none();
        self.qkv.as_ref().filter(|_| plain)
    }
    fn fused_gate_up(&self) -> Option<&Tensor> {
        let plain = self.gate.lora.is_none() && self.up.lora.is_none();
        self.gate_up.as_ref().filter(|_| plain)
    }

    /// `down(gelu(gate(h)) ⊙ up(h))`.
    fn mlp(&self, h: &Tensor) -> Result<Tensor> {
        let (g, u) = match self.fused_gate_up() {
            Some(w) => {
                let f = self.gate.out_dim();
                let y = Linear::new(w.clone(), None).forward(h)?;
                (y.narrow(2, 0, f)?, y.narrow(2, f, f)?)
            }
            None => (self.gate.forward(h)?, self.up.forward(h)?),
        };
        Ok(self.down.forward(&(act::gelu_tanh(&g)? * u)?)?)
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

/// One joint-attention layer over the concatenation of `streams` (in order), optionally
/// attending to a cached block shared by `groups` query batches.
pub fn joint_layer(
    streams: &[StreamIn<'_>],
    cos: &Tensor,
    sin: &Tensor,
    past: Option<&KvBlock>,
    groups: usize,
    mask: &Tensor,
    want_probs: bool,
) -> Result<JointOut> {
    let cfg0 = streams[0].cfg;
    let (nh, nkv, hd) = (cfg0.num_heads, cfg0.num_kv_heads, cfg0.head_dim);
    let mut qs = Vec::with_capacity(streams.len());
    let mut ks = Vec::with_capacity(streams.len());
    let mut vs = Vec::with_capacity(streams.len());
    let mut lens = Vec::with_capacity(streams.len());
    for s in streams {
        let (b, t, _) = s.x.dims3()?;
        let h = gemma_rms_norm(s.x, &s.layer.input_norm, s.cfg.rms_norm_eps)?;
        let h = h.to_dtype(s.layer.q.weight.dtype())?;
        let heads_first = |y: Tensor, heads: usize| -> Result<Tensor> {
            Ok(y.contiguous()?
                .reshape((b, t, heads, hd))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let (q, k, v) = match s.layer.fused_qkv() {
            Some(w) => {
                let y = Linear::new(w.clone(), None).forward(&h)?;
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
        qs.push(heads_first(q, nh)?);
        ks.push(heads_first(k, nkv)?);
        vs.push(heads_first(v, nkv)?);
        lens.push(t);
    }
    let cat = |xs: &[Tensor]| -> Result<Tensor> {
        Ok(if xs.len() == 1 {
            xs[0].clone()
        } else {
            Tensor::cat(xs, 2)?
        })
    };
    let q = apply_rope(&cat(&qs)?, cos, sin)?;
    let k = apply_rope(&cat(&ks)?, cos, sin)?;
    let v = cat(&vs)?;
    let new = KvBlock { k, v };
    let scale = (hd as f64).powf(-0.5);
    let a = attention(&q, &new, past, groups, Some(mask), scale, want_probs)?;
    let mut xs = Vec::with_capacity(streams.len());
    let mut start = 0;
    for (s, &t) in streams.iter().zip(&lens) {
        let part = a.out.narrow(1, start, t)?;
        start += t;
        let part = part.to_dtype(s.layer.o.weight.dtype())?;
        let attn = s.layer.o.forward(&part)?.to_dtype(s.x.dtype())?;
        let x = (s.x + attn)?;
        let h = gemma_rms_norm(&x, &s.layer.post_attn_norm, s.cfg.rms_norm_eps)?;
        let h = h.to_dtype(s.layer.up.weight.dtype())?;
        let ff = s.layer.mlp(&h)?;
        xs.push((x + ff.to_dtype(s.x.dtype())?)?);
    }
    Ok(JointOut {
        xs,
        kv: new,
        probs: a.probs,
    })
}
