//! π0 composed from its parts, like openpi's `Pi0` (`src/openpi/models/pi0.py`): the prefix
//! encoder (eq. base-prefix), the joint backbone, the action head, AtVLA's crop embedding
//! (eq. aug-prefix) and the Euler sampler; plus the flow-matching loss. Loading from a policy
//! directory is [`crate::model::load`]'s.
//!
//! Conventions follow openpi/LeRobot: **t = 1 is noise, t = 0 is data**;
//! `x_t = t·ε + (1 − t)·a`, `u_t = ε − a`; Euler with `dt = −1/N` from `t = 1`.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::action_head::ActionHead;
use crate::model::backbone::{AttentionLayout, ForwardOptions, JointBackbone, Past, Streams};
use crate::model::box_head::{self, BoxHead, BOX_HEAD};
use crate::model::cache::{PrefillOptions, PrefixCache};
use crate::model::checkpoint::{self, TensorSource};
use crate::model::crop_embedding::{self, CropPositionMlp, CROP_POS_MLP};
use crate::model::params::{Params, ShapeWalk};
use crate::model::prefix::{Prefix, PrefixEncoder, PrefixInputs};
use crate::model::sampler::{self, SampleOptions, SampleOutput};
use crate::nn::Kernels;

// Directory loading lives in its own module; these paths stay where callers import them.
pub use crate::model::load::{load_config, open_checkpoint, LoadOptions};

/// π0 (+ AtVLA's registers and crop-position MLP).
pub struct Pi0Model {
    pub cfg: Pi0Config,
    pub device: Device,
    /// dtype of the Gemma matrices and embedder; the vision path, norms and the small
    /// projections stay f32 (as in LeRobot/openpi PyTorch).
    pub dtype: DType,
    /// Kernels of the inference passes (prefix embedding, prefill, sampling, crop prefill); the
    /// loss always runs [`Kernels::Differentiable`].
    pub kernels: Kernels,
    pub encoder: PrefixEncoder,
    pub backbone: JointBackbone,
    pub action_head: ActionHead,
    /// AtVLA's crop-position MLP (eq. aug-prefix), when the checkpoint has one.
    pub crop_pos: Option<CropPositionMlp>,
    /// The box head `L_cp` trains, when the checkpoint has one.
    pub box_head: Option<BoxHead>,
    /// Training only: recompute each joint layer in the backward of [`Self::loss`]
    /// (`nn::remat`); `None` keeps the plain graph.
    pub recompute: Option<crate::nn::remat::Recomputation>,
}

/// PaliGemma's `model` node and the expert's, under openpi's `paligemma_with_expert` module.
pub(crate) const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
pub(crate) const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";

/// One velocity evaluation of [`Pi0Model::velocity`].
#[derive(Debug, Clone, Copy)]
pub struct VelocityOptions {
    /// Query rows per cache row (K samples share one cached prefix).
    pub groups: usize,
    /// Also return each layer's head-mean attention probabilities.
    pub probs: bool,
}

impl Default for VelocityOptions {
    fn default() -> Self {
        Self {
            groups: 1,
            probs: false,
        }
    }
}

/// One training forward ([`Pi0Model::training_pass`]).
pub struct TrainingPass {
    /// `(u_t − v_θ(x_t, t))²`, `[B, H, A]`.
    pub elementwise: Tensor,
    /// Per layer, head-mean attention `[B, N, N]` over `[prefix ; suffix]` (when asked).
    pub probs: Option<Vec<Tensor>>,
    /// Gemma's last hidden state over the prefix `[B, S_p, d_LLM]`, before its final norm.
    pub prefix_hidden: Option<Tensor>,
}

impl Pi0Model {
    /// Reads every part under the checkpoint root `root`, in checkpoint order (the order random
    /// initialisation draws in).
    fn build(root: &Params, cfg: &Pi0Config, dtype: DType) -> Result<Self> {
        let paligemma = root.pp(PALIGEMMA);
        Ok(Self {
            cfg: cfg.clone(),
            device: root.device().clone(),
            dtype,
            kernels: Kernels::INFERENCE,
            encoder: PrefixEncoder::load(&paligemma, cfg, dtype)?,
            backbone: JointBackbone::load(
                &paligemma.pp("language_model"),
                &root.pp(EXPERT),
                cfg,
                dtype,
            )?,
            action_head: ActionHead::load(root, cfg)?,
            crop_pos: cfg
                .crop_pos_hidden
                .map(|h| CropPositionMlp::load(&root.pp(CROP_POS_MLP), h, cfg.llm.width))
                .transpose()?,
            box_head: cfg
                .box_head_hidden
                .map(|h| BoxHead::load(&root.pp(BOX_HEAD), h, cfg.llm.width))
                .transpose()?,
            recompute: None,
        })
    }

    /// Loads every tensor from `src` (canonical names) onto `device`.
    pub fn load(
        src: &dyn TensorSource,
        cfg: &Pi0Config,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let mut m = Self::build(&Params::new(src, device), cfg, dtype)?;
        m.backbone.stack_projections()?;
        m.backbone.pack_weights()?;
        Ok(m)
    }

    /// Loads for training: as [`Pi0Model::load`], without stacking the projections, so that
    /// each layer reads its weights (possibly `Var`s an optimiser updates in place) directly
    /// rather than a stacked copy taken at load time.
    pub fn load_unstacked(
        src: &dyn TensorSource,
        cfg: &Pi0Config,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        Self::build(&Params::new(src, device), cfg, dtype)
    }

    /// Random weights (tests, demos, benchmarks at the real shape), with the parameters.
    pub fn random(
        cfg: &Pi0Config,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<(Self, BTreeMap<String, Tensor>)> {
        let params = checkpoint::random_params(cfg, seed, device)?;
        let m = Self::load(&params, cfg, dtype, device)?;
        Ok((m, params))
    }

    /// Eq. base-prefix on the inference kernels: see [`PrefixEncoder::embed_prefix`].
    pub fn embed_prefix(&self, inp: &PrefixInputs) -> Result<Prefix> {
        self.encoder.embed_prefix(inp, self.kernels)
    }

    /// Eq. base-prefix on the given kernels (`Differentiable` for a prefix the loss trains).
    ///
    /// With [`Self::recompute`] set and the differentiable kernels (training), SigLIP's blocks
    /// are recomputed in the backward as the joint layers are.
    pub fn embed_prefix_with(&self, inp: &PrefixInputs, kernels: Kernels) -> Result<Prefix> {
        let remat = self
            .recompute
            .as_ref()
            .filter(|_| kernels == Kernels::Differentiable);
        self.encoder.embed_prefix_recomputed(inp, kernels, remat)
    }

    /// The crop segment of eq. aug-prefix: see [`crop_embedding::embed_crop`].
    pub fn embed_crop(&self, crop: &Tensor, box_normalized: [f32; 4]) -> Result<Tensor> {
        crop_embedding::embed_crop(
            &self.encoder,
            self.crop_pos.as_ref(),
            crop,
            box_normalized,
            self.activation_dtype(),
            self.kernels,
        )
    }

    /// The crop segments of a batch (`[B, 3, S, S]` crops, one normalised box each) on the
    /// given kernels: see [`crop_embedding::embed_crops`]. Training recomputes SigLIP's blocks
    /// as for the base views when [`Self::recompute`] is set.
    pub fn embed_crops_with(
        &self,
        crops: &Tensor,
        boxes_normalized: &[[f32; 4]],
        kernels: Kernels,
    ) -> Result<Tensor> {
        let remat = self
            .recompute
            .as_ref()
            .filter(|_| kernels == Kernels::Differentiable);
        crop_embedding::embed_crops(
            &self.encoder,
            self.crop_pos.as_ref(),
            crops,
            boxes_normalized,
            self.activation_dtype(),
            kernels,
            remat,
        )
    }

    /// Suffix tokens of π0: see [`ActionHead::embed_suffix`].
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Tensor> {
        self.action_head
            .embed_suffix(state, x_t, t, self.activation_dtype())
    }

    /// The dtype of the residual stream: f32 on the CPU for bf16 weights (which only feed the
    /// GEMMs, see `nn::gemm`), else [`Self::dtype`].
    pub fn activation_dtype(&self) -> DType {
        crate::nn::gemm::activation_dtype(self.dtype, &self.device)
    }

    /// Runs the backbone over the prefix once (`[prefix, None]`) and returns its KV cache.
    pub fn prefill(&self, prefix: &Prefix, opts: PrefillOptions) -> Result<PrefixCache> {
        let layout = AttentionLayout::fresh(&prefix.valid, &prefix.ar, &self.cfg, &self.device)?;
        let streams = Streams {
            prefix: Some(&prefix.embs),
            suffix: None,
        };
        let fwd = ForwardOptions {
            kernels: self.kernels,
            probs: opts.probs,
            hidden: opts.hidden,
        };
        let out = self.backbone.forward(streams, &layout, None, fwd)?;
        let hidden = out.hidden.map(|layers| {
            layers
                .into_iter()
                .filter_map(|h| h.into_iter().next())
                .collect()
        });
        Ok(PrefixCache {
            kv: out.kv,
            valid: prefix.valid.clone(),
            layout: prefix.layout.clone(),
            probs: out.probs,
            hidden,
        })
    }

    /// Appends a segment (e.g. the crop tokens of eq. aug-prefix) to a cached prefix
    /// (`[segment, None]` + cache): only the new tokens run through the backbone; they see the
    /// cached valid tokens and each other, positions continue after the prefix, and cached
    /// tokens never see them.
    pub fn extend_cache(
        &self,
        cache: &PrefixCache,
        embs: &Tensor,
        valid: &[Vec<bool>],
        camera: usize,
    ) -> Result<PrefixCache> {
        let (b, sc, _) = embs.dims3()?;
        if b != cache.batch() || valid.len() != b || valid.iter().any(|v| v.len() != sc) {
            return Err(Error::input(
                "crop segment batch/length does not match the cache",
            ));
        }
        // The segment opens a new block: the cached prefix cannot see it.
        let mut ar = vec![0u8; sc];
        if let Some(a) = ar.first_mut() {
            *a = 1;
        }
        let layout =
            AttentionLayout::after_cache(cache, |i| i, valid, &ar, &self.cfg, &self.device)?;
        let x = embs.to_dtype(self.activation_dtype())?;
        let streams = Streams {
            prefix: Some(&x),
            suffix: None,
        };
        let past = Past {
            kv: &cache.kv,
            groups: 1,
        };
        let fwd = ForwardOptions {
            kernels: self.kernels,
            probs: false,
            hidden: false,
        };
        let out = self.backbone.forward(streams, &layout, Some(past), fwd)?;
        let kv = cache
            .kv
            .iter()
            .zip(&out.kv)
            .map(|(past, new)| past.concat(new))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut seq = cache.layout.clone();
        seq.crops.push((camera, cache.len(), sc));
        let valid: Vec<Vec<bool>> = cache
            .valid
            .iter()
            .zip(valid)
            .map(|(a, n)| a.iter().chain(n.iter()).copied().collect())
            .collect();
        Ok(PrefixCache {
            kv,
            valid,
            layout: seq,
            probs: None,
            hidden: None,
        })
    }

    /// `v_θ(x_t, t | cache)`: the expert over the suffix (`[None, suffix]` + cache).
    /// Query batch `b·groups + g` reads cache batch `b`. With `opts.probs`, also each layer's
    /// head-mean attention `[Bq, S_suffix, S_prefix + S_suffix]`.
    pub fn velocity(
        &self,
        cache: &PrefixCache,
        state_q: &Tensor,
        x_t: &Tensor,
        t: f32,
        opts: VelocityOptions,
    ) -> Result<(Tensor, Option<Vec<Tensor>>)> {
        let VelocityOptions {
            groups,
            probs: want_probs,
        } = opts;
        let (bq, h, _) = x_t.dims3()?;
        if bq != cache.batch() * groups {
            return Err(Error::input(format!(
                "x_t batch {bq} is not cache batch {} × groups {groups}",
                cache.batch()
            )));
        }
        let suffix = self.embed_suffix(state_q, x_t, &vec![t; bq])?;
        let svalid = vec![true; 1 + h];
        let sar = self.action_head.suffix_ar();
        let layout = AttentionLayout::after_cache(
            cache,
            |q| q / groups,
            &vec![svalid; bq],
            &sar,
            &self.cfg,
            &self.device,
        )?;
        let streams = Streams {
            prefix: None,
            suffix: Some(&suffix),
        };
        let past = Past {
            kv: &cache.kv,
            groups,
        };
        let fwd = ForwardOptions {
            kernels: self.kernels,
            probs: want_probs,
            hidden: false,
        };
        let out = self.backbone.forward(streams, &layout, Some(past), fwd)?;
        let v = self.read_velocity(out.suffix, self.kernels)?;
        Ok((v, out.probs))
    }

    /// The expert's final norm and the action read-out.
    fn read_velocity(&self, suffix_out: Option<Tensor>, kernels: Kernels) -> Result<Tensor> {
        let x = suffix_out.ok_or_else(|| Error::internal("joint backbone lost the suffix"))?;
        self.action_head
            .velocity(&self.backbone.expert.final_norm(&x, kernels)?)
    }

    /// The Euler sampler (see [`sampler::euler`]) from `x = noise` at `t = 1` to `t = 0`.
    /// `noise` is `[B·groups, H, A]`: `groups` chunks per cached prefix, batched (not K prefills).
    pub fn sample(
        &self,
        cache: &PrefixCache,
        state: &Tensor,
        noise: &Tensor,
        groups: usize,
        opts: &SampleOptions,
    ) -> Result<SampleOutput> {
        self.check_state(state, cache.batch())?;
        let (bq, h, a) = noise.dims3()?;
        if h != self.cfg.action_horizon
            || a != self.cfg.max_action_dim
            || bq != cache.batch() * groups
        {
            return Err(Error::input(format!(
                "noise must be [{}, {}, {}], got {:?}",
                cache.batch() * groups,
                self.cfg.action_horizon,
                self.cfg.max_action_dim,
                noise.dims()
            )));
        }
        let state_q = repeat_rows(state, groups)?;
        sampler::euler(noise, self.cfg.num_steps, opts, |x, t, capture| {
            self.velocity(
                cache,
                &state_q,
                x,
                t,
                VelocityOptions {
                    groups,
                    probs: capture,
                },
            )
        })
    }

    fn check_state(&self, state: &Tensor, b: usize) -> Result<()> {
        if state.dims() != [b, self.cfg.max_state_dim] {
            return Err(Error::input(format!(
                "state must be [{b}, {}] (padded), got {:?}",
                self.cfg.max_state_dim,
                state.dims()
            )));
        }
        let finite = state
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            return Err(Error::input("state contains NaN or infinite values"));
        }
        Ok(())
    }

    /// One uncached joint forward over `[prefix ; suffix]` with differentiable kernels (the
    /// training forward of openpi `Pi0.compute_loss`). Returns the velocity `[B, H, A]`.
    pub fn joint_velocity(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
    ) -> Result<Tensor> {
        let fwd = ForwardOptions {
            kernels: Kernels::Differentiable,
            probs: false,
            hidden: false,
        };
        Ok(self.joint_forward(prefix, state, x_t, t, fwd)?.0)
    }

    /// As [`Self::joint_velocity`] on the inference kernels, also returning every layer's
    /// head-mean attention over the whole sequence, `[B, S_p + S_s, S_p + S_s]` (the square
    /// matrices a rollout multiplies).
    pub fn joint_velocity_with_probs(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let fwd = ForwardOptions {
            kernels: self.kernels,
            probs: true,
            hidden: false,
        };
        let (v, p, _) = self.joint_forward(prefix, state, x_t, t, fwd)?;
        Ok((v, p.unwrap_or_default()))
    }

    /// `[prefix, suffix]` through the backbone, no cache.
    fn joint_forward(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
        fwd: ForwardOptions,
    ) -> Result<(Tensor, Option<Vec<Tensor>>, Option<Tensor>)> {
        let b = prefix.valid.len();
        self.check_state(state, b)?;
        let (bx, h, _) = x_t.dims3()?;
        if bx != b || t.len() != b {
            return Err(Error::input(format!(
                "x_t batch {bx} and {} times must match the prefix batch {b}",
                t.len()
            )));
        }
        let suffix = self.embed_suffix(state, x_t, t)?;
        let ar: Vec<u8> = prefix
            .ar
            .iter()
            .chain(self.action_head.suffix_ar().iter())
            .copied()
            .collect();
        let joint: Vec<Vec<bool>> = prefix
            .valid
            .iter()
            .map(|v| {
                v.iter()
                    .copied()
                    .chain(std::iter::repeat_n(true, 1 + h))
                    .collect()
            })
            .collect();
        let layout = AttentionLayout::fresh(&joint, &ar, &self.cfg, &self.device)?;
        let streams = Streams {
            prefix: Some(&prefix.embs),
            suffix: Some(&suffix),
        };
        if let (Some(r), false) = (&self.recompute, fwd.hidden) {
            if fwd.kernels == Kernels::Differentiable {
                let (xp, xs, probs) = self.backbone.forward_recomputed(
                    &prefix.embs,
                    &suffix,
                    &layout,
                    r,
                    fwd.probs,
                )?;
                return Ok((self.read_velocity(Some(xs), fwd.kernels)?, probs, Some(xp)));
            }
        }
        let out = self.backbone.forward(streams, &layout, None, fwd)?;
        let v = self.read_velocity(out.suffix, fwd.kernels)?;
        Ok((v, out.probs, out.prefix))
    }

    /// Flow-matching loss, element-wise `[B, H, A]`: `(u_t − v_θ(x_t, t))²` with
    /// `x_t = t·ε + (1 − t)·a`, `u_t = ε − a` (openpi `Pi0.compute_loss`; LeRobot
    /// `PI0Pytorch.forward` returns it unreduced). Always on differentiable kernels; `prefix`
    /// must come from them too ([`Self::embed_prefix_with`]), or the vision path gets no gradient.
    pub fn loss(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &[f32],
    ) -> Result<Tensor> {
        Ok(self
            .training_pass(prefix, state, actions, noise, time, false)?
            .elementwise)
    }

    /// The training forward of [`Self::loss`], with what AtVLA's objectives read besides the
    /// element-wise loss: with `probs`, every layer's head-mean attention `[B, N, N]` over the
    /// joint sequence, differentiable (`L_ag`, [`crate::objective::grounding`]; with recomputation
    /// they leave each recomputed layer beside its outputs), and Gemma's last prefix hidden
    /// state (`L_cp`, [`crate::model::box_head`]).
    pub fn training_pass(
        &self,
        prefix: &Prefix,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &[f32],
        probs: bool,
    ) -> Result<TrainingPass> {
        if prefix.kernels != Kernels::Differentiable {
            return Err(Error::input(format!(
                "loss: the prefix was embedded with {:?} kernels, which return no gradient; \
                 embed it with `embed_prefix_with(.., Kernels::Differentiable)`",
                prefix.kernels
            )));
        }
        let b = actions.dim(0)?;
        if time.len() != b || noise.dims() != actions.dims() {
            return Err(Error::input(
                "loss: time must have B entries and noise the actions' shape",
            ));
        }
        let t = Tensor::from_vec(time.to_vec(), (b, 1, 1), &self.device)?;
        let x_t = (t.broadcast_mul(noise)? + (1.0 - &t)?.broadcast_mul(actions)?)?;
        let u_t = (noise - actions)?;
        let fwd = ForwardOptions {
            kernels: Kernels::Differentiable,
            probs,
            hidden: false,
        };
        let (v_t, probs, prefix_hidden) = self.joint_forward(prefix, state, &x_t, time, fwd)?;
        Ok(TrainingPass {
            elementwise: (u_t - v_t)?.sqr()?,
            probs,
            prefix_hidden,
        })
    }

    /// `b̂` of the box head ([`crate::model::box_head`]) from a training pass's prefix hidden
    /// state: Gemma's final norm, the mean over the valid base-prefix tokens (the crop segment
    /// excluded), the MLP. `[B, 4]`, normalised `(x1, y1, x2, y2)`.
    pub fn predict_box(&self, prefix: &Prefix, prefix_hidden: &Tensor) -> Result<Tensor> {
        let head = self.box_head.as_ref().ok_or_else(|| {
            Error::config(
                "L_cp needs a box head (box_head_hidden; `atvla train` adds one with add.box_head)",
            )
        })?;
        let normed = self
            .backbone
            .llm
            .final_norm(prefix_hidden, Kernels::Differentiable)?;
        let base_len = prefix
            .layout
            .crops
            .first()
            .map_or(prefix.embs.dim(1)?, |&(_, start, _)| start);
        head.forward(&box_head::masked_mean(&normed, &prefix.valid, base_len)?)
    }

    /// One action chunk per batch row from the observation inputs (no gate): the base π0 path
    /// (openpi `Pi0.sample_actions`).
    pub fn sample_actions(
        &self,
        inp: &PrefixInputs,
        state: &Tensor,
        noise: &Tensor,
    ) -> Result<Tensor> {
        let prefix = self.embed_prefix(inp)?;
        let cache = self.prefill(&prefix, PrefillOptions::default())?;
        Ok(self
            .sample(&cache, state, noise, 1, &SampleOptions::default())?
            .actions)
    }
}

/// Every parameter key `cfg` reads, with its shape, in the order the layers read them: the
/// model's constructors run over a [`ShapeWalk`], so this list is never written by hand.
pub fn param_shapes(cfg: &Pi0Config, device: &Device) -> Result<Vec<(String, Vec<usize>)>> {
    cfg.validate()?;
    let walk = ShapeWalk::default();
    Pi0Model::build(&Params::new(&walk, device), cfg, DType::F32)?;
    Ok(walk.into_shapes())
}

/// Repeats each row `groups` times (`[B, Ds]` → `[B·groups, Ds]`).
fn repeat_rows(t: &Tensor, groups: usize) -> Result<Tensor> {
    if groups == 1 {
        return Ok(t.clone());
    }
    let b = t.dim(0)?;
    let idx: Vec<u32> = (0..(b * groups) as u32)
        .map(|i| i / groups as u32)
        .collect();
    Ok(t.index_select(&Tensor::from_vec(idx, (b * groups,), t.device())?, 0)?)
}
