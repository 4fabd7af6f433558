//! AtVLA: a π0 vision-language-action policy with register tokens and
//! uncertainty-gated, attention-guided visual refinement.

pub mod policy;
