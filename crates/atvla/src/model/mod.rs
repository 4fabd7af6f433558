//! The π0 model with AtVLA's register tokens, by component (as openpi's `Pi0`): the prefix
//! encoder (vision tower + registers, projector, text embedding), the joint backbone (Gemma +
//! action expert in one attention, one runner over optional streams), the action head, the
//! crop embedding, the Euler sampler, `Pi0Model` composing them, and loading it from a policy
//! directory.

pub mod action_head;
pub mod backbone;
pub mod box_head;
pub mod cache;
pub mod checkpoint;
pub mod crop_embedding;
pub mod gemma;
pub mod load;
pub mod masks;
pub mod params;
pub mod pi0;
pub mod prefix;
pub mod sampler;
pub mod time;
pub mod vision;

pub use checkpoint::{CheckpointLayout, Weights};
// The model's public surface: callers import from `atvla::model`, not from the file a type lives in.
pub use crate::nn::Kernels;
pub use cache::{PrefillOptions, PrefixCache};
pub use crop_embedding::CropPositionMlp;
pub use pi0::{load_config, param_shapes, LoadOptions, Pi0Model, VelocityOptions};
pub use prefix::{Prefix, PrefixInputs, PrefixLayout};
pub use sampler::{gaussian_noise, SampleOptions, SampleOutput, SampleTrace};
