//! An embedded demonstration task for AtVLA, in Rust: a seeded tabletop seen from above at 448×448
//! (plus a 128×128 wrist view), whose target is singled out by a detail of a few pixels that the
//! policy's 224 input nearly loses, a scripted expert with realistic noise, and a recorder writing
//! its demonstrations as a LeRobot v3.0 dataset with the task-relevant box b^gt of every frame.
//!
//! - [`scene`]: the fixed task definition (objects, detail, instruction) and the colour of a world point.
//! - [`render`]: both cameras as views of one scene (they agree geometrically by construction).
//! - [`env`]: `Env::reset(seed)` → [`env::Observation`], `Env::step(action)` → [`env::StepResult`].
//! - [`expert`]: the scripted expert.
//! - [`record`]: `record_demos` → a LeRobot dataset plus `boxes.jsonl` in the `atvla_dataset::boxes` format.

pub mod env;
pub mod expert;
pub mod record;
pub mod render;
pub mod scene;

pub use env::{Env, Observation, Progress, StepResult};
pub use expert::{Expert, ExpertConfig};
pub use record::{record_demos, RecordConfig, RecordSummary};
pub use scene::Scene;

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the episode is over after {steps} steps: reset before stepping again")]
    EpisodeOver { steps: usize },
    #[error("action[{index}] is {value}, not a finite number")]
    BadAction { index: usize, value: f32 },
    #[error("no seeds to record")]
    NoSeeds,
    #[error("the expert failed all {0} episodes: nothing to record")]
    NothingRecorded(usize),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Dataset(#[from] atvla_dataset::DatasetError),
}
