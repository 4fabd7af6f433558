//! Differentiable primitives. Everything here is built from candle ops that carry gradients
//! (candle-nn's fused RmsNorm / LayerNorm / softmax_last_dim / rope / sdpa silently drop them;
//! see `reference/candle-notes.md` §2), so the same code serves inference and training.

pub mod act;
pub mod attention;
pub mod blas;
#[cfg(test)]
pub mod gradcheck;
pub mod linear;
pub mod norm;
pub mod rope;

pub use attention::{attention, AttentionOutput, KvBlock};
pub use linear::{Linear, Lora};
