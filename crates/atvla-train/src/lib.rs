//! `atvla train`: every weight update. π0's own flow-matching objective (or AtVLA's,
//! `atvla::objective`) fine-tuned on a LeRobot dataset over a frozen base checkpoint: trainable
//! sets by name ([`select`]), f32 parameters and LoRA adapters over the base ([`params`]), AdamW
//! with groups, clipping and accumulation ([`optim`]), learning-rate schedules ([`schedule`]),
//! the step ([`step`]), and the run around them.
//!
//! ```text
//! LeRobot dataset ─ Loader (seeded order) ─ embodiment (state, delta actions, norm stats) ─▶ Batch
//! Batch ─ step::train_step (loss, backward, reduce, AdamW) ─▶ metrics.jsonl, loss.png
//! every save_every steps ─▶ checkpoints/NNNNNN/{pretrained_model, training_state}, last → NNNNNN
//! ```
//!
//! A run is a pure function of (config, dataset, base checkpoint, step): the data order comes
//! from the loader's seeded shuffle, the noise and time of step `s` from a generator seeded by
//! (seed, s), so a run killed at any point and resumed from its last checkpoint retraces the
//! uninterrupted run's losses bit for bit.
//!
//! AtVLA's staged post-training (`curriculum`) is a sequence of such runs, one per phase, each
//! starting from the model the one before exported.

pub mod config;
pub mod crops;
pub mod curriculum;
pub mod data;
pub mod error;
pub mod metrics;
pub mod optim;
pub mod params;
pub mod plot;
pub mod presets;
pub mod schedule;
pub mod select;
pub mod state;
pub mod step;
pub mod trainer;

pub use config::TrainConfig;
pub use curriculum::Curriculum;
pub use error::{Result, TrainError};
pub use optim::{AdamW, AdamWConfig, GradReducer, Grads, ParamGroup, SingleProcess};
pub use params::TrainableParams;
pub use schedule::Schedule;
pub use select::{LoraSpec, TrainableSpec};
pub use step::{train_step, StepOptions, StepReport};
pub use trainer::{Trainer, TrainerPaths};
