//! Inference-time algorithms of AtVLA (gate, rollout, window search).
//!
//! Pure functions over plain slices (no candle), one paper equation per function:
//!
//! * [`gate`]: the gate `U_t > τ` as a type (never / above τ / always);
//! * [`uncertainty`]: sample-disagreement score `U_t` (eq. `eq:uncertainty`) and the mean chunk;
//! * [`rollout`]: square per-layer attention matrices from a KV-cached pi0, attention rollout
//!   (eqs. `eq:rollout-layer-app`, `eq:rollout-app`) and the per-view saliency maps;
//! * [`window`]: contrastive window search (eq. `eq:crop-window-app`), invalid-rollout rules and
//!   the mapping of the crop back to the original observation;
//! * [`cost`]: the Q4 cost model `C_AtVLA / C_π0`;
//! * [`calibrate`]: trigger-threshold calibration (eq. `eq:threshold-selection`).

pub mod atvla;
pub mod calibrate;
pub mod cost;
pub mod gate;
pub mod rollout;
pub mod uncertainty;
pub mod window;
