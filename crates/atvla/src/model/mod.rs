//! The π0 model with AtVLA's register tokens: vision tower, projector, Gemma backbone and action
//! expert joined in two-stream attention, π0's masks and positions, flow matching.

pub mod checkpoint;
pub mod gemma;
pub mod masks;
pub mod pi0;
pub mod time;
pub mod vision;

pub use checkpoint::{CheckpointLayout, Weights};
// The model's public surface: callers import from `atvla::model`, not from the file a type lives in.
pub use pi0::{
    gaussian_noise, load_config, Pi0Model, PrefillOptions, Prefix, PrefixCache, PrefixInputs,
    SampleOptions, SampleOutput, SampleTrace,
};
