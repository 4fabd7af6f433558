//! Layers from candle primitives that carry gradients, so the same code serves training and
//! inference, plus a typed switch ([`Kernels`]) to candle-nn's fused, gradient-free ops for
//! inference-only passes (those ops return no gradient: `apply_op*_no_bwd` in
//! `candle-nn/src/ops.rs`).

pub mod act;
pub mod attention;
pub mod blas;
pub mod gemm;
#[cfg(test)]
pub mod gradcheck;
pub mod kernels;
pub mod linear;
pub mod mkl;
pub mod norm;
pub mod onepass;
pub mod paths;
pub mod remat;
pub mod rope;
pub(crate) mod wide;

pub use attention::{attention, AttentionOptions, AttentionOutput, KvBlock};
pub use kernels::Kernels;
pub use linear::{Linear, Lora};
