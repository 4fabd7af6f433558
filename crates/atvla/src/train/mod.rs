//! Training π0 for its flow-matching objective over a frozen base: trainable sets by name
//! ([`select`]), f32 parameters and LoRA adapters over the base ([`params`]), the loss as
//! LeRobot computes it ([`loss`]), AdamW with groups and clipping ([`optim`]), learning-rate
//! schedules ([`schedule`]), per-block recomputation ([`remat`]), the batch interface
//! ([`batch`]) and AtVLA's attention-grounding objective `L_ag` ([`grounding`]).

pub mod batch;
pub mod grounding;
pub mod loss;
pub mod optim;
pub mod params;
pub mod remat;
pub mod schedule;
pub mod select;
pub mod step;

pub use batch::{Batch, BatchSource, CropBatch};
pub use loss::{flow_matching_loss, training_loss, LossTerms, Objectives};
pub use optim::{AdamW, AdamWConfig, GradReducer, Grads, ParamGroup, SingleProcess};
pub use params::TrainableParams;
pub use schedule::Schedule;
pub use select::{LoraSpec, TrainableSpec};
pub use step::{train_step, StepOptions, StepReport};
