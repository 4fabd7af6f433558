//! Inference-time algorithms of AtVLA and the policy that runs them.
//!
//! The policy ([`atvla`]) is a sequence of stages: [`observation`] (prepare), encode and prefill,
//! sample K, gate, locate (rollout → saliency → window) and refine (eq. `eq:aug-prefix`); what a
//! call decided comes back as [`diagnostics::Diagnostics`], an invalid rollout as the one
//! [`InvalidRollout`] type.
//!
//! The algorithms are pure functions over plain slices (no candle), one paper equation per
//! function:
//!
//! * [`gate`]: the gate `U_t > τ` as a type (never / above τ / always);
//! * [`uncertainty`]: sample-disagreement score `U_t` (eq. `eq:uncertainty`) and the mean chunk;
//! * [`rollout`]: square per-layer attention matrices from a KV-cached pi0, attention rollout
//!   (eqs. `eq:rollout-layer-app`, `eq:rollout-app`) and the per-view saliency maps;
//! * [`window`]: contrastive window search (eq. `eq:crop-window-app`), invalid-rollout rules and
//!   the mapping of the crop back to the original observation;
//! * [`invalid`]: the reasons a rollout is invalid (Appendix "Invalid Rollout Handling");
//! * [`cost`]: the Q4 cost model `C_AtVLA / C_π0`;
//! * [`calibrate`]: trigger-threshold calibration (eq. `eq:threshold-selection`).
//!
//! [`open`] turns a policy directory (weights, embodiment, stats, tokenizer) into the policy.

pub mod atvla;
pub mod calibrate;
pub mod cost;
pub mod diagnostics;
pub mod gate;
pub mod invalid;
mod locate;
pub mod observation;
pub mod open;
mod refine;
pub mod rollout;
pub mod uncertainty;
pub mod window;

pub use invalid::InvalidRollout;
pub use locate::Selection;
