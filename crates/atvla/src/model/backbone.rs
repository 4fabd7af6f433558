//! The joint backbone: the PaliGemma language model (prefix stream) and the action expert
//! (suffix stream) in one attention per layer, run by ONE function over optional streams and an
//! optional past cache, like openpi's `PaliGemmaWithExpert` call in `src/openpi/models/pi0.py`:
//! prefill is `[prefix, None]`, a denoising step `[None, suffix]` + cache, the crop prefill
//! `[crop, None]` + cache, training `[prefix, suffix]`.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::cache::PrefixCache;
use crate::model::gemma::{joint_layer, GemmaStream, LayerContext, StreamIn};
use crate::model::masks::{additive, block_after_cache, make_att_2d, positions};
use crate::model::params::Params;
use crate::nn::onepass::head_mean;
use crate::nn::remat::{Block, Recomputation};
use crate::nn::rope::rope_tables;
use crate::nn::{Kernels, KvBlock};

/// The two Gemma stacks of π0 (same depth and head geometry, checked by `Pi0Config::validate`).
pub struct JointBackbone {
    /// PaliGemma's Gemma-2B: reads the prefix stream.
    pub llm: GemmaStream,
    /// The 300M action expert: reads the suffix stream.
    pub expert: GemmaStream,
}

/// The tokens entering one call, per stream (`[B, S_i, width_i]`, in the backbone's dtype).
#[derive(Clone, Copy, Default)]
pub struct Streams<'a> {
    /// Prefix tokens (base prefix `C_t^b`, or a crop segment of eq. aug-prefix).
    pub prefix: Option<&'a Tensor>,
    /// Suffix tokens `[state; actions + time]` of π0.
    pub suffix: Option<&'a Tensor>,
}

/// A cached block every layer attends to; query batch `b·groups + g` reads cache batch `b`.
#[derive(Clone, Copy)]
pub struct Past<'a> {
    pub kv: &'a [KvBlock],
    pub groups: usize,
}

/// What a joint call computes besides its outputs.
#[derive(Debug, Clone, Copy)]
pub struct ForwardOptions {
    pub kernels: Kernels,
    /// Keep each layer's head-mean attention `[Bq, S, S_past + S]`.
    pub probs: bool,
    /// Keep each layer's output per present stream.
    pub hidden: bool,
}

/// The additive mask `[Bq, 1, S, S_past + S]` and the RoPE tables `[Bq, S, head_dim]` of a call.
pub struct AttentionLayout {
    /// π0's prefix-LM mask, additive.
    pub mask: Tensor,
    /// RoPE `cos` / `sin` at each token's position.
    pub cos: Tensor,
    pub sin: Tensor,
}

impl AttentionLayout {
    /// A call without a cache (the prefill, the uncached training forward): row `b` holds the
    /// tokens `valid[b]` whose blocks open where `ar` is 1 (π0's `make_att_2d_masks`), at
    /// positions counted over its valid tokens from 0.
    pub fn fresh(valid: &[Vec<bool>], ar: &[u8], cfg: &Pi0Config, device: &Device) -> Result<Self> {
        let pos: Vec<Vec<i64>> = valid.iter().map(|v| positions(v, 0)).collect();
        let masks: Vec<Vec<Vec<bool>>> = valid.iter().map(|v| make_att_2d(v, ar)).collect();
        Self::new(&masks, &pos, cfg, device)
    }

    /// A call after the cached prefix (a crop segment, a denoising step): query row `q` reads
    /// cache row `row_of(q)` (the K samples of one observation share its row); this call's
    /// tokens `valid[q]` see every valid cached token and each other by the blocks of `ar`,
    /// and the cache cannot see them; positions continue after the row's valid cached tokens.
    pub fn after_cache(
        cache: &PrefixCache,
        row_of: impl Fn(usize) -> usize,
        valid: &[Vec<bool>],
        ar: &[u8],
        cfg: &Pi0Config,
        device: &Device,
    ) -> Result<Self> {
        let (mut pos, mut masks) = (
            Vec::with_capacity(valid.len()),
            Vec::with_capacity(valid.len()),
        );
        for (q, v) in valid.iter().enumerate() {
            let b = row_of(q);
            let past = cache.valid.get(b).ok_or_else(|| {
                Error::internal(format!(
                    "query row {q} reads cache row {b} of {}",
                    cache.batch()
                ))
            })?;
            pos.push(positions(v, cache.n_valid(b)));
            masks.push(block_after_cache(past, v, ar));
        }
        Self::new(&masks, &pos, cfg, device)
    }

    /// From boolean mask rows `[Bq][S][S_past + S]` and positions `[Bq][S]` (`model::masks`);
    /// every call builds them through [`Self::fresh`] or [`Self::after_cache`].
    fn new(
        masks: &[Vec<Vec<bool>>],
        positions: &[Vec<i64>],
        cfg: &Pi0Config,
        device: &Device,
    ) -> Result<Self> {
        let mask = additive(masks, device)?;
        let (cos, sin) = rope_tables(positions, cfg.llm.head_dim, cfg.rope_theta, device)?;
        Ok(Self { mask, cos, sin })
    }
}

/// Outputs of a joint call (before the final norms).
pub struct JointOutput {
    /// The prefix stream's last hidden state `[B, S_p, d_LLM]`, if it ran.
    pub prefix: Option<Tensor>,
    /// The suffix stream's last hidden state `[Bq, 1 + H, d_E]`, if it ran.
    pub suffix: Option<Tensor>,
    /// Per layer, keys/values of this call's tokens (streams in order), post-RoPE.
    pub kv: Vec<KvBlock>,
    pub probs: Option<Vec<Tensor>>,
    /// Per layer, the output of each present stream in order.
    pub hidden: Option<Vec<Vec<Tensor>>>,
}

impl JointBackbone {
    /// Reads the language model under `llm` and the expert under `expert` (`GemmaModel`s).
    pub fn load(llm: &Params, expert: &Params, cfg: &Pi0Config, dtype: DType) -> Result<Self> {
        Ok(Self {
            llm: GemmaStream::load(llm, &cfg.llm, dtype)?,
            expert: GemmaStream::load(expert, &cfg.expert, dtype)?,
        })
    }

    /// See [`crate::model::gemma::GemmaLayer::stack_projections`].
    pub fn stack_projections(&mut self) -> Result<()> {
        self.llm.stack_projections()?;
        self.expert.stack_projections()
    }

    /// See [`crate::model::gemma::GemmaLayer::pack_weights`].
    pub fn pack_weights(&mut self) -> Result<()> {
        self.llm.pack_weights()?;
        self.expert.pack_weights()
    }

    /// The training pass `[prefix, suffix]` (no cache, differentiable kernels) with each joint
    /// layer recomputed in the backward ([`crate::nn::remat`], as openpi's `nn.remat` per
    /// layer): only each layer's input and output stay alive between forward and backward.
    /// Returns both streams' last hidden states, and with `probs` each layer's head-mean
    /// attention `[B, S, S]` (differentiable: it leaves each recomputed block beside the hidden
    /// states, in their dtype, so a loss on it backpropagates through the recomputation).
    pub fn forward_recomputed(
        &self,
        prefix: &Tensor,
        suffix: &Tensor,
        layout: &AttentionLayout,
        remat: &Recomputation,
        probs: bool,
    ) -> Result<(Tensor, Tensor, Option<Vec<Tensor>>)> {
        let (pd, sd) = (prefix.dims().to_vec(), suffix.dims().to_vec());
        let np = prefix.elem_count();
        let nh = np + suffix.elem_count();
        let (b, s) = (pd[0], pd[1] + sd[1]);
        let mut kept = probs.then(Vec::new);
        // One tensor through the recomputation op: both streams, flattened and joined.
        let mut x = Tensor::cat(&[prefix.flatten_all()?, suffix.flatten_all()?], 0)?;
        for (lp, le) in self.llm.layers.iter().zip(&self.expert.layers) {
            let (lp, le) = (lp.clone(), le.clone());
            let (cp, ce) = (self.llm.cfg.clone(), self.expert.cfg.clone());
            let (cos, sin) = (layout.cos.clone(), layout.sin.clone());
            let mask = layout.mask.clone();
            let (pd, sd) = (pd.clone(), sd.clone());
            let block: Block = Arc::new(move |x: &Tensor| {
                let xp = x.narrow(0, 0, np)?.reshape(pd.as_slice())?;
                let xs = x.narrow(0, np, x.dim(0)? - np)?.reshape(sd.as_slice())?;
                let ctx = LayerContext {
                    cos: &cos,
                    sin: &sin,
                    mask: &mask,
                    groups: 1,
                    probs,
                    kernels: Kernels::Differentiable,
                };
                let ins = [
                    StreamIn {
                        layer: &lp,
                        cfg: &cp,
                        x: &xp,
                    },
                    StreamIn {
                        layer: &le,
                        cfg: &ce,
                        x: &xs,
                    },
                ];
                let out = joint_layer(&ins, &ctx, None)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                let mut parts = vec![out.xs[0].flatten_all()?, out.xs[1].flatten_all()?];
                if let Some(p) = &out.probs {
                    parts.push(head_mean(p)?.to_dtype(parts[0].dtype())?.flatten_all()?);
                }
                Tensor::cat(&parts, 0)
            });
            let y = remat.checkpoint(block, &x)?;
            if let Some(k) = kept.as_mut() {
                k.push(y.narrow(0, nh, b * s * s)?.reshape((b, s, s))?);
                x = y.narrow(0, 0, nh)?;
            } else {
                x = y;
            }
        }
        let xp = x.narrow(0, 0, np)?.reshape(pd.as_slice())?;
        let xs = x.narrow(0, np, nh - np)?.reshape(sd.as_slice())?;
        Ok((xp, xs, kept))
    }

    /// Every layer over the present streams, joined in one attention per layer.
    pub fn forward(
        &self,
        streams: Streams<'_>,
        layout: &AttentionLayout,
        past: Option<Past<'_>>,
        opts: ForwardOptions,
    ) -> Result<JointOutput> {
        if streams.prefix.is_none() && streams.suffix.is_none() {
            return Err(Error::internal("joint backbone called without any stream"));
        }
        let depth = self.llm.layers.len();
        if let Some(p) = past {
            if p.kv.len() != depth {
                return Err(Error::input(format!(
                    "cache has {} layers, the backbone {depth}",
                    p.kv.len()
                )));
            }
        }
        let ctx = LayerContext {
            cos: &layout.cos,
            sin: &layout.sin,
            mask: &layout.mask,
            groups: past.map(|p| p.groups).unwrap_or(1),
            probs: opts.probs,
            kernels: opts.kernels,
        };
        let mut xp = streams.prefix.cloned();
        let mut xs = streams.suffix.cloned();
        let mut kv = Vec::with_capacity(depth);
        let mut probs = opts.probs.then(Vec::new);
        let mut hidden = opts.hidden.then(Vec::new);
        for (l, (lp, le)) in self.llm.layers.iter().zip(&self.expert.layers).enumerate() {
            let mut ins = Vec::with_capacity(2);
            if let Some(x) = &xp {
                ins.push(StreamIn {
                    layer: lp,
                    cfg: &self.llm.cfg,
                    x,
                });
            }
            if let Some(x) = &xs {
                ins.push(StreamIn {
                    layer: le,
                    cfg: &self.expert.cfg,
                    x,
                });
            }
            let out = joint_layer(&ins, &ctx, past.map(|p| &p.kv[l]))?;
            kv.push(out.kv);
            if let (Some(p), Some(pr)) = (probs.as_mut(), out.probs) {
                // The rollout averages over heads (eq. rollout-layer-app): keep only the mean.
                p.push(head_mean(&pr)?);
            }
            if let Some(h) = hidden.as_mut() {
                h.push(out.xs.clone());
            }
            let mut it = out.xs.into_iter();
            if xp.is_some() {
                xp = it.next();
            }
            if xs.is_some() {
                xs = it.next();
            }
        }
        Ok(JointOutput {
            prefix: xp,
            suffix: xs,
            kv,
            probs,
            hidden,
        })
    }
}
