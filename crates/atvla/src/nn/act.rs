//! Activations.

use candle_core::{Result, Tensor};

/// `gelu_pytorch_tanh`: `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))` (SigLIP MLP, Gemma FFN).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    // candle's `gelu` is the tanh approximation and has a backward pass.
    x.gelu()
}

/// `silu(x) = x·σ(x)` (π0's action–time MLP).
pub fn silu(x: &Tensor) -> Result<Tensor> {
    x.silu()
}
