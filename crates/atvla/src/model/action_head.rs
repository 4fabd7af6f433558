//! π0's action head: the suffix embedding of state and noisy actions with the flow-matching time,
//! and the velocity read-out `v_θ` (openpi `Pi0.embed_suffix` and `action_out_proj` in
//! `src/openpi/models/pi0.py`; LeRobot `PI0Pytorch.embed_suffix`).

use candle_core::{DType, Tensor};

use crate::config::Pi0Config;
use crate::error::Result;
use crate::model::params::Params;
use crate::model::time::posemb_sincos;
use crate::nn::{act, Linear};

/// The five f32 projections around the action expert.
pub struct ActionHead {
    /// `s → d_E`: the state token.
    pub state_proj: Linear,
    /// `a → d_E`: each noisy action `x_t`.
    pub action_in_proj: Linear,
    /// `d_E → a`: the velocity `v_θ` of each action token.
    pub action_out_proj: Linear,
    /// `[action; posemb(t)] → d_E → d_E` with SiLU (π0's action–time MLP).
    pub action_time_mlp_in: Linear,
    pub action_time_mlp_out: Linear,
    width: usize,
    horizon: usize,
    min_period: f64,
    max_period: f64,
}

impl ActionHead {
    /// Reads the projections at the checkpoint's top level (`state_proj`, `action_in_proj`, …).
    pub fn load(p: &Params, cfg: &Pi0Config) -> Result<Self> {
        let (de, a, f32) = (cfg.expert.width, cfg.max_action_dim, DType::F32);
        Ok(Self {
            state_proj: p.pp("state_proj").linear(de, cfg.max_state_dim, f32)?,
            action_in_proj: p.pp("action_in_proj").linear(de, a, f32)?,
            action_out_proj: p.pp("action_out_proj").linear(a, de, f32)?,
            action_time_mlp_in: p.pp("action_time_mlp_in").linear(de, 2 * de, f32)?,
            action_time_mlp_out: p.pp("action_time_mlp_out").linear(de, de, f32)?,
            width: de,
            horizon: cfg.action_horizon,
            min_period: cfg.min_period,
            max_period: cfg.max_period,
        })
    }

    /// Suffix tokens `[state_proj(s); MLP([action_in_proj(x_t), posemb(t)])]`, `[Bq, 1 + H, d_E]`
    /// in `dtype`; `t` holds one time per batch row.
    pub fn embed_suffix(
        &self,
        state: &Tensor,
        x_t: &Tensor,
        t: &[f32],
        dtype: DType,
    ) -> Result<Tensor> {
        let (bq, h, _) = x_t.dims3()?;
        let de = self.width;
        let st = self
            .state_proj
            .forward(&state.to_dtype(DType::F32)?)?
            .unsqueeze(1)?;
        let mut temb = Vec::with_capacity(bq * de);
        for &ti in t {
            temb.extend(posemb_sincos(ti, de, self.min_period, self.max_period));
        }
        let temb = Tensor::from_vec(temb, (bq, 1, de), x_t.device())?.broadcast_as((bq, h, de))?;
        let a = self.action_in_proj.forward(&x_t.to_dtype(DType::F32)?)?;
        let at = Tensor::cat(&[&a, &temb.contiguous()?], 2)?;
        let at = self
            .action_time_mlp_out
            .forward(&act::silu(&self.action_time_mlp_in.forward(&at)?)?)?;
        Ok(Tensor::cat(&[&st, &at], 1)?.to_dtype(dtype)?)
    }

    /// Autoregressive flags of the suffix: the state starts a block, the actions start the next
    /// one and see each other (`ar = [1, 1, 0, …]`).
    pub fn suffix_ar(&self) -> Vec<u8> {
        suffix_ar(self.horizon)
    }

    /// `v_θ`: the action tokens of the expert's normed output `[Bq, 1 + H, d_E]` → `[Bq, H, A]`.
    pub fn velocity(&self, expert_out: &Tensor) -> Result<Tensor> {
        let x = expert_out
            .narrow(1, 1, self.horizon)?
            .to_dtype(DType::F32)?;
        Ok(self.action_out_proj.forward(&x)?)
    }
}

/// `[1, 1, 0, …, 0]` of length `1 + horizon`.
fn suffix_ar(horizon: usize) -> Vec<u8> {
    let mut ar = vec![0u8; 1 + horizon];
    ar[0] = 1;
    if horizon > 0 {
        ar[1] = 1;
    }
    ar
}

#[cfg(test)]
mod tests {
    #[test]
    fn suffix_blocks() {
        assert_eq!(super::suffix_ar(3), vec![1, 1, 0, 0]);
        assert_eq!(super::suffix_ar(0), vec![1]);
    }
}
