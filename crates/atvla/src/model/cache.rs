//! The backbone's KV cache of a prefix (openpi `Pi0.sample_actions` fills it with one
//! `[prefix, None]` call and reuses it in every denoising step; the paper's K samples share it and
//! the crop segment of eq. aug-prefix extends it).

use candle_core::Tensor;

use crate::model::prefix::PrefixLayout;
use crate::nn::KvBlock;

/// Options of the prefix pass.
#[derive(Debug, Clone, Copy, Default)]
pub struct PrefillOptions {
    /// Keep each layer's attention probabilities, averaged over heads (the rollout's prefix rows).
    pub probs: bool,
    /// Keep each layer's output hidden states (parity tests, probes).
    pub hidden: bool,
}

/// Keys/values of every backbone layer over the cached tokens, with their validity and layout.
pub struct PrefixCache {
    /// Per layer, post-RoPE `[B, kv_heads, S, head_dim]`.
    pub kv: Vec<KvBlock>,
    /// `[B][S]`
    pub valid: Vec<Vec<bool>>,
    pub layout: PrefixLayout,
    /// Per layer, the head-mean attention `[B, S, S]` (prefix rows of the rollout) when requested.
    pub probs: Option<Vec<Tensor>>,
    /// Per layer `[B, S, D]` when requested.
    pub hidden: Option<Vec<Tensor>>,
}

impl PrefixCache {
    /// Cache batch `B`.
    pub fn batch(&self) -> usize {
        self.valid.len()
    }
    /// Cached sequence length `S` (base prefix plus any appended crop segments).
    pub fn len(&self) -> usize {
        self.valid.first().map(|v| v.len()).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Valid cached tokens of batch row `b`: where the next segment's positions start.
    pub fn n_valid(&self, b: usize) -> usize {
        self.valid
            .get(b)
            .map(|v| v.iter().filter(|&&x| x).count())
            .unwrap_or(0)
    }
}
