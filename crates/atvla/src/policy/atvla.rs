//! The AtVLA policy: one call from an observation to an action chunk, with the paper's
//! uncertainty gate and attention-guided crop refinement (Method §Uncertainty-Gated Action
//! Prediction and §Attention-Guided Local Refinement; Appendix "Uncertainty-Gated Refinement",
//! "Attention Rollout and Crop Extraction").
//!
//! [`AtvlaPolicy::infer`] runs six stages, each a method that returns a value:
//!
//! ```text
//! prepare            images → resize-with-pad 224, prompt → tokens, state → padded
//! encode + prefill   vision(+registers) → Π → prefix → KV cache (once)
//! sample K           K chunks batched over the cache (attention captured at Q only if the gate
//!                    can fire) → mean chunk, U_t (eq. uncertainty)
//! gate               U_t > τ (Gate::fires)
//! locate             rollout → 16×16 saliency per view → contrastive window   [locate.rs]
//! refine             crop from the original image → vision → Π + e_b → prefill the crop
//!                    segment on the cache → one more chunk                     [refine.rs]
//! ```
//!
//! Invalid rollouts (Appendix "Invalid Rollout Handling") return the base prediction, with the
//! rule that failed in [`Diagnostics::invalid_reason`].

use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::Tensor;

use crate::data::tokenizer::PromptTokenizer;
use crate::error::{Error, Result};
use crate::model::{gaussian_noise, Pi0Model, PrefillOptions, PrefixCache, SampleOptions};
use crate::policy::diagnostics::{Phase, PhaseTimer};
use crate::policy::gate::Gate;
use crate::policy::invalid::InvalidRollout;
use crate::policy::locate::{Located, Selection};
use crate::policy::observation::{prepare, Prepared};
use crate::policy::refine::Refined;
use crate::policy::rollout::RolloutConfig;
use crate::policy::uncertainty::{mean_chunk, uncertainty, ChunkShape, DEFAULT_TRANSLATIONAL_DIMS};
use crate::policy::window::WindowConfig;

pub use crate::policy::diagnostics::{Diagnostics, PhaseTimes};
pub use crate::policy::observation::Observation;

pub use atvla_types::Mode;

#[derive(Debug, Clone)]
pub struct PolicyConfig {
    pub mode: Mode,
    /// `K`, chunks sampled for the gate (default 4).
    pub samples: usize,
    /// `K_r`, chunks drawn on the crop-extended prefix when refinement fires, with the first
    /// `K_r` of the K noise rows, their mean executed (default 1, the paper's single refined
    /// generation; at most K).
    pub refine_samples: usize,
    /// `h`, actions executed before the next query (per embodiment; LIBERO replans every 5).
    pub horizon_executed: usize,
    /// When to refine: never, `U_t > τ` (τ calibrated per embodiment), or always.
    pub gate: Gate,
    /// `D_tr`, translational action dims (default the first three).
    pub translational_dims: Vec<usize>,
    pub rollout: RolloutConfig,
    /// The window search; the default (the paper's, on 224 px) is scaled to another model input
    /// size ([`WindowConfig::for_input`]).
    pub window: WindowConfig,
    /// Return the saliency maps in the diagnostics.
    pub return_saliency: bool,
    /// Return the crop image fed to the vision tower in the diagnostics (debugging; a copy of
    /// `3·224²` floats per refined call).
    pub return_crop: bool,
    /// Seed of the sampler noise; each call advances it.
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Atvla,
            samples: 4,
            refine_samples: 1,
            horizon_executed: 5,
            gate: Gate::Never,
            translational_dims: DEFAULT_TRANSLATIONAL_DIMS.to_vec(),
            rollout: RolloutConfig::default(),
            window: WindowConfig::default(),
            return_saliency: false,
            return_crop: false,
            seed: 0,
        }
    }
}

/// The chunk in the model's (normalised, padded) action space, `[H, A]`, and what the call decided.
pub type PolicyOutput = atvla_types::ActionReply<Diagnostics>;

pub struct AtvlaPolicy {
    pub model: Pi0Model,
    pub tokenizer: Option<PromptTokenizer>,
    pub cfg: PolicyConfig,
    calls: AtomicU64,
}

/// Stage "sample K": the base prediction.
struct BaseSample {
    /// `[H, A]`: the mean of the K chunks (the chunk itself when K = 1).
    mean: Vec<f32>,
    /// `[H, A]`: the first of the K chunks (drawn with the noise the refined chunk reuses), kept
    /// only when this call can refine, so the confident path copies nothing.
    first: Option<Vec<f32>>,
    /// `U_t` (eq. uncertainty), when K ≥ 2.
    uncertainty: Option<f64>,
    /// Attention of the captured steps `Q` (empty unless the gate can fire).
    probs: Vec<(usize, Vec<Tensor>)>,
}

impl AtvlaPolicy {
    pub fn new(
        model: Pi0Model,
        tokenizer: Option<PromptTokenizer>,
        cfg: PolicyConfig,
    ) -> Result<Self> {
        if cfg.mode == Mode::Registers && model.cfg.vision.num_registers == 0 {
            return Err(Error::config(
                "mode `registers` needs a checkpoint with register tokens",
            ));
        }
        if cfg.mode == Mode::Atvla && cfg.samples < 2 && cfg.gate.needs_uncertainty() {
            return Err(Error::config("the uncertainty gate needs K ≥ 2 samples"));
        }
        // Mode atvla refines with K_r of its K noise rows; external-crop draws K_r rows.
        if cfg.refine_samples == 0
            || (cfg.mode == Mode::Atvla && cfg.refine_samples > cfg.samples.max(1))
        {
            return Err(Error::config(format!(
                "K_r = {} refined chunks must lie in 1..=K = {}",
                cfg.refine_samples,
                cfg.samples.max(1)
            )));
        }
        if cfg.horizon_executed == 0 || cfg.horizon_executed > model.cfg.action_horizon {
            return Err(Error::config(format!(
                "h = {} must be in 1..={} (the chunk length)",
                cfg.horizon_executed, model.cfg.action_horizon
            )));
        }
        cfg.gate.validate().map_err(Error::config)?;
        let mut cfg = cfg;
        // Q is numbered on the model's own Euler schedule.
        cfg.rollout.num_steps = model.cfg.num_steps;
        cfg.rollout
            .step_indices()
            .map_err(|e| Error::config(e.to_string()))?;
        // The paper's windows are defined on 224 px; on another model input they scale.
        let size = model.cfg.vision.image_size;
        if cfg.window == WindowConfig::default() && size != cfg.window.input_size {
            cfg.window = WindowConfig::for_input(size, model.cfg.vision.patch_size);
        }
        if cfg.window.input_size != model.cfg.vision.image_size {
            return Err(Error::config(format!(
                "window search runs on the {} px model input, configured for {}",
                model.cfg.vision.image_size, cfg.window.input_size
            )));
        }
        if let Some(&d) = cfg
            .translational_dims
            .iter()
            .find(|&&d| d >= model.cfg.max_action_dim)
        {
            return Err(Error::config(format!(
                "translational dim {d} is outside the {} action dims",
                model.cfg.max_action_dim
            )));
        }
        if matches!(cfg.mode, Mode::Atvla | Mode::ExternalCrop) && model.crop_pos.is_none() {
            tracing::warn!(
                "the checkpoint has no crop-position MLP: crop tokens carry no box embedding e_b"
            );
        }
        Ok(Self {
            model,
            tokenizer,
            cfg,
            calls: AtomicU64::new(0),
        })
    }

    /// Restarts the sampler noise stream at `seed` (closed-loop evaluation: each episode's noise
    /// then depends on its own seed, not on the episodes before it).
    pub fn reset_noise(&mut self, seed: u64) {
        self.cfg.seed = seed;
        self.calls.store(0, Ordering::Relaxed);
    }

    /// Gives the model back (e.g. to run it under another configuration).
    pub fn into_model(self) -> Pi0Model {
        self.model
    }

    /// Whether attention must be captured during the base pass.
    pub fn gate_can_fire(&self) -> bool {
        self.cfg.mode == Mode::Atvla && self.cfg.gate.can_fire()
    }

    /// One control step: the stages of the module docs in order, then the chunk and the
    /// diagnostics assembled from their values. Bad observations are `Error::Input`.
    pub fn infer(&self, obs: &Observation) -> Result<PolicyOutput> {
        let mut timer = PhaseTimer::start();
        let prep = timer.time(Phase::Preprocess, || {
            prepare(&self.model, self.tokenizer.as_ref(), obs)
        })?;
        let cache = self.encode_and_prefill(&prep, &mut timer)?;
        let noise = self.next_noise()?;
        let base = timer.time(Phase::Sampling, || self.sample_k(&cache, &prep, &noise))?;
        let fired = self.gate(base.uncertainty);
        let located = self.locate(obs, &prep, &cache, &base, fired, &mut timer)?;
        let refined = match located.as_ref().map(|l| &l.crop) {
            Some(Ok(sel)) => Some(self.refine(obs, &prep, &cache, &noise, sel, &mut timer)?),
            _ => None,
        };
        Ok(self.output(base, fired, located, refined, timer.finish()))
    }

    /// Where the policy would crop `obs`, without refining: prepare, encode and prefill, sample
    /// K with attention captured at `Q`, locate (rollout → saliency → window). An invalid rollout
    /// is the inner `Err`. The training curriculum's rollout crops (eq. crop-curriculum) come
    /// from here, so they are the deployed path's crops on the current weights. Needs a gate
    /// that can fire (the attention is captured only then).
    pub fn locate_crop(
        &self,
        obs: &Observation,
    ) -> Result<std::result::Result<Selection, InvalidRollout>> {
        if !self.gate_can_fire() || self.cfg.mode != Mode::Atvla {
            return Err(Error::config(
                "locate_crop needs mode atvla with a gate that can fire (Gate::Always)",
            ));
        }
        let mut timer = PhaseTimer::start();
        let prep = prepare(&self.model, self.tokenizer.as_ref(), obs)?;
        let cache = self.encode_and_prefill(&prep, &mut timer)?;
        let noise = self.next_noise()?;
        let base = self.sample_k(&cache, &prep, &noise)?;
        Ok(self
            .locate_by_attention(&cache, &base.probs, &prep.geoms, &mut timer)?
            .crop)
    }

    /// Stage "encode and prefill": the base prefix (eq. base-prefix) and its KV cache, with the
    /// prefix attention kept when the gate can fire (the rollout's prefix rows).
    fn encode_and_prefill(&self, prep: &Prepared, timer: &mut PhaseTimer) -> Result<PrefixCache> {
        let prefix = timer.time(Phase::Vision, || self.model.embed_prefix(&prep.inputs))?;
        let opts = PrefillOptions {
            probs: self.gate_can_fire(),
            hidden: false,
        };
        timer.time(Phase::Prefill, || self.model.prefill(&prefix, opts))
    }

    /// `[K, H, A]` sampler noise; the seed advances with every call.
    fn next_noise(&self) -> Result<Tensor> {
        let m = &self.model;
        let k = match self.cfg.mode {
            Mode::Atvla => self.cfg.samples.max(1),
            Mode::ExternalCrop => self.cfg.refine_samples,
            Mode::Pi0 | Mode::Registers => 1,
        };
        let call = self.calls.fetch_add(1, Ordering::Relaxed);
        let seed = self.cfg.seed.wrapping_add(call);
        let shape = [k, m.cfg.action_horizon, m.cfg.max_action_dim];
        gaussian_noise(&shape, seed, &m.device)
    }

    /// Stage "sample K": K chunks over one cache (one per noise row), their mean and `U_t`.
    fn sample_k(&self, cache: &PrefixCache, prep: &Prepared, noise: &Tensor) -> Result<BaseSample> {
        let m = &self.model;
        let (k, horizon, action_dim) = noise.dims3()?;
        let capture_steps = if self.gate_can_fire() {
            self.cfg
                .rollout
                .step_indices()
                .map_err(|e| Error::config(e.to_string()))?
        } else {
            Vec::new()
        };
        let opts = SampleOptions {
            capture_steps,
            trace: false,
        };
        let out = m.sample(cache, &prep.state, noise, k, &opts)?;
        let chunks = out.actions.flatten_all()?.to_vec1::<f32>()?;
        let can_refine = self.gate_can_fire() || self.cfg.mode == Mode::ExternalCrop;
        let first = can_refine.then(|| chunks[..horizon * action_dim].to_vec());
        if k < 2 {
            return Ok(BaseSample {
                mean: chunks,
                first,
                uncertainty: None,
                probs: out.probs,
            });
        }
        let shape = ChunkShape {
            samples: k,
            horizon,
            action_dim,
        };
        let (h, dims) = (self.cfg.horizon_executed, &self.cfg.translational_dims);
        let u = uncertainty(&chunks, shape, h, dims)
            .map_err(|e| Error::internal(format!("uncertainty: {e}")))?;
        let mean = mean_of(&chunks, shape)?;
        Ok(BaseSample {
            mean,
            first,
            uncertainty: Some(u),
            probs: out.probs,
        })
    }

    /// Stage "gate": whether this step refines. In mode `atvla` only [`Gate::fires`] decides; an
    /// external box always refines; the base modes never do.
    fn gate(&self, u: Option<f64>) -> bool {
        match self.cfg.mode {
            Mode::Atvla => self.cfg.gate.fires(u),
            Mode::ExternalCrop => true,
            Mode::Pi0 | Mode::Registers => false,
        }
    }

    /// Stage "locate": the caller's box in mode `external-crop`, else rollout → saliency → window
    /// when the gate fired (or the caller's box, when one is given in mode `atvla`); `None` when
    /// nothing is to be refined.
    fn locate(
        &self,
        obs: &Observation,
        prep: &Prepared,
        cache: &PrefixCache,
        base: &BaseSample,
        fired: bool,
        timer: &mut PhaseTimer,
    ) -> Result<Option<Located>> {
        Ok(match self.cfg.mode {
            Mode::ExternalCrop => Some(Located {
                crop: Ok(self.external_selection(obs, prep)?),
                saliency: None,
            }),
            // The caller's box replaces the rollout's (the gate still decides when): the
            // controls of the embedded demo that move the crop elsewhere.
            Mode::Atvla if fired && obs.crop.is_some() => Some(Located {
                crop: Ok(self.external_selection(obs, prep)?),
                saliency: None,
            }),
            Mode::Atvla if fired => {
                Some(self.locate_by_attention(cache, &base.probs, &prep.geoms, timer)?)
            }
            Mode::Atvla | Mode::Pi0 | Mode::Registers => None,
        })
    }

    /// The chunk and the diagnostics, assembled once from the stage values.
    fn output(
        &self,
        base: BaseSample,
        fired: bool,
        located: Option<Located>,
        refined: Option<Refined>,
        times: PhaseTimes,
    ) -> PolicyOutput {
        let (crop, saliency) = located.map_or((None, None), |l| (Some(l.crop), l.saliency));
        let (sel, invalid_reason) = match crop {
            Some(Ok(sel)) => (Some(sel), None),
            Some(Err(reason)) => (None, Some(reason)),
            None => (None, None),
        };
        // Calibration (eq. threshold-selection) compares both paths on one sample.
        let (actions, base_actions, base_first, crop_image) = match refined {
            Some(r) => (r.actions, Some(base.mean), base.first, r.crop),
            None => (base.mean, None, None, None),
        };
        let diagnostics = Diagnostics {
            mode: Some(self.cfg.mode),
            uncertainty: base.uncertainty,
            tau: self.cfg.gate.tau(),
            fired,
            refined: base_actions.is_some(),
            invalid_reason,
            crop: sel,
            base_actions,
            base_first_sample: base_first,
            saliency,
            crop_image,
            times,
        };
        PolicyOutput {
            actions,
            horizon: self.model.cfg.action_horizon,
            action_dim: self.model.cfg.max_action_dim,
            diagnostics,
        }
    }
}

/// The mean chunk of `chunks` (eq. uncertainty-app's `Ā`): the base path's K samples and the
/// refined path's `K_r`.
pub(crate) fn mean_of(chunks: &[f32], shape: ChunkShape) -> Result<Vec<f32>> {
    mean_chunk(chunks, shape).map_err(|e| Error::internal(format!("mean chunk: {e}")))
}
