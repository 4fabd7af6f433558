//! The embedded demo's closed loop: an AtVLA policy drives the tabletop task of
//! `atvla-sim` through the same path `atvla serve` takes — the embodiment maps the robot state
//! into model space, [`atvla::policy::atvla::AtvlaPolicy::infer`] answers, the embodiment maps
//! the chunk back to robot actions — replanning every `h` steps, on held-out seeds.
//!
//! - [`closed_loop`]: controllers (the policy, or the scripted expert as a reference), episodes
//!   and their summary (success with a Wilson interval, trigger rate, policy time per step);
//! - [`filmstrip`]: one PNG per episode, the frames the policy saw with the crop box drawn
//!   whenever refinement fired;
//! - [`probe`]: ridge probes (held-out R²) of what the vision tokens hold;
//! - [`stats`]: the paired comparisons of the report (exact McNemar test, bootstrap interval of
//!   the paired difference) and the AUROC of `U_t`.

pub mod closed_loop;
pub mod filmstrip;
pub mod probe;

/// The paired statistics of the report (they live beside calibration, which uses them too).
pub use atvla_train::stats;

pub use closed_loop::{
    evaluate, run_episode, wilson_interval, Call, Controller, CropSource, Episode,
    ExpertController, LoopConfig, Plan, PolicyController, Summary,
};

/// What stops a closed-loop evaluation.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Model(#[from] atvla::Error),
    #[error(transparent)]
    Sim(#[from] atvla_sim::SimError),
    #[error("embodiment: {0}")]
    Embodiment(String),
    #[error("image: {0}")]
    Image(#[from] atvla::data::image::ImageOpsError),
    #[error("{0}")]
    Config(String),
}

impl From<atvla_types::ShapeError> for DemoError {
    fn from(e: atvla_types::ShapeError) -> Self {
        DemoError::Image(e.into())
    }
}

pub type Result<T> = std::result::Result<T, DemoError>;
