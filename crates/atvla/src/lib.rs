//! AtVLA: a π0 vision-language-action policy with register tokens and
//! uncertainty-gated, attention-guided visual refinement, on candle.

pub mod alloc;
pub mod config;
pub mod data;
pub mod error;
pub mod model;
pub mod nn;
pub mod objective;
pub mod policy;
pub mod threads;

pub use config::{GemmaConfig, Pi0Config, VisionConfig};
pub use error::{Error, Result};
