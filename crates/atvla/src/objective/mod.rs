//! What training minimises, as functions of the model: the training batch ([`batch`]), π0's
//! flow-matching loss as LeRobot computes it and AtVLA's joint objective
//! `L = L_π0 + λ_cp·L_cp + λ_ag·L_ag` (eq. `eq:training-objective`, [`loss`]), and the
//! attention-grounding term `L_ag` over the differentiable rollout (eq. `eq:ag-loss`,
//! [`grounding`]). The weight updates that minimise it (optimiser, schedules, trainable sets,
//! LoRA parameters, the step) are the `atvla-train` crate's.

pub mod batch;
pub mod grounding;
pub mod loss;

pub use batch::{Batch, BatchSource, CropBatch};
pub use loss::{flow_matching_loss, training_loss, LossTerms, Objectives};
