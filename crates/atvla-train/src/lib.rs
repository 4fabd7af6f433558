//! `atvla train`: π0's own flow-matching objective fine-tuned on a LeRobot dataset, over a frozen
//! base checkpoint, with any set of trainable parameters (`atvla::train`).
//!
//! ```text
//! LeRobot dataset ─ Loader (seeded order) ─ embodiment (state, delta actions, norm stats) ─▶ Batch
//! Batch ─ atvla::train::train_step (loss, backward, reduce, AdamW) ─▶ metrics.jsonl, loss.png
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
pub mod heldout;
pub mod metrics;
pub mod offline;
pub mod plot;
pub mod scatter;
pub mod state;
pub mod stats;
pub mod trainer;

pub use config::TrainConfig;
pub use curriculum::Curriculum;
pub use error::{Result, TrainError};
pub use trainer::{Trainer, TrainerPaths};
