//! Inference-time algorithms of AtVLA (gate, rollout, window search).
