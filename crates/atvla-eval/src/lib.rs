//! Evaluation of a trained policy, offline and in closed loop.
//!
//! Offline, on the held-out episodes of a LeRobot dataset (`atvla eval offline`, `atvla
//! calibrate`):
//! - [`heldout`]: a run's held-out episodes as observations with their target chunks;
//! - [`offline`]: the action error, the refinement gain Δe, the τ\* records of eq.
//!   threshold-selection, Δe by U decile, the AUROC of U, the spec with τ written back;
//! - [`scatter`]: the U-vs-Δe picture (`u_vs_delta_e.png`).
//!
//! In closed loop, the embedded demo: an AtVLA policy drives the tabletop task of `atvla-sim`
//! through the same path `atvla serve` takes — the embodiment maps the robot state into model
//! space, [`atvla::policy::atvla::AtvlaPolicy::infer`] answers, the embodiment maps the chunk
//! back to robot actions — replanning every `h` steps, on held-out seeds.
//!
//! - [`closed_loop`]: controllers (the policy, or the scripted expert as a reference), episodes
//!   and their summary (success with a Wilson interval, trigger rate, policy time per step);
//! - [`sim`]: one policy directory opened as `atvla serve` opens it and evaluated on held-out
//!   seeds into a directory (`atvla eval sim`);
//! - [`report`]: `atvla demo`'s report: every row on the same seeds, the paired tests, the
//!   pictures, the probes and `report.md` with its verdict;
//! - [`filmstrip`]: one PNG per episode, the frames the policy saw with the crop box drawn
//!   whenever refinement fired;
//! - [`probe`]: ridge probes (held-out R²) of what the vision tokens hold;
//! - [`stats`]: the paired comparisons of the report (exact McNemar test, bootstrap interval of
//!   the paired difference) and the AUROC of `U_t`.
//!
//! Every function reports the one [`Error`].

pub mod closed_loop;
pub mod error;
pub mod filmstrip;
pub mod heldout;
pub mod offline;
pub mod probe;
pub mod report;
pub mod scatter;
pub mod sim;
pub mod stats;

pub use closed_loop::{
    evaluate, run_episode, wilson_interval, Call, Controller, CropSource, Episode,
    ExpertController, LoopConfig, Plan, PolicyController, Summary,
};

pub use error::{Context, Error, Result};
