//! π0's flow-matching objective, as LeRobot's `PI0Policy.forward` (lerobot 0.6.1
//! `policies/pi0/modeling_pi0.py`) computes it.

use candle_core::{Device, Tensor};
use rand::Rng;

use crate::error::Result;
use crate::model::pi0::Pi0Model;
use crate::nn::Kernels;
use crate::train::batch::Batch;

/// Beta(α, 1)'s first parameter in π0's time sampling.
pub const TIME_BETA_ALPHA: f64 = 1.5;
/// `t = Beta(1.5, 1)·0.999 + 0.001`: keeps `t` off 0.
pub const TIME_SCALE: f64 = 0.999;
pub const TIME_OFFSET: f64 = 0.001;

/// One time per row, `t = s·0.999 + 0.001` with `s ~ Beta(1.5, 1)` (openpi `Pi0.compute_loss`,
/// LeRobot `sample_time`). Beta(α, 1) has CDF `x^α`, so `s = u^{1/α}` for `u ~ U(0, 1)`:
/// the same distribution as torch's sampler, not the same draws.
pub fn sample_time(rng: &mut impl Rng, b: usize) -> Vec<f32> {
    (0..b)
        .map(|_| {
            let u: f64 = rng.random();
            (u.powf(1.0 / TIME_BETA_ALPHA) * TIME_SCALE + TIME_OFFSET) as f32
        })
        .collect()
}

/// `N(0, I)` noise of `shape`.
pub fn sample_noise(rng: &mut impl Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    use rand_distr::{Distribution, StandardNormal};
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

/// `mean((u_t − v_t)²)` over the first `action_dim` action dimensions (LeRobot truncates the
/// element-wise loss `[B, H, max_action_dim]` to the dataset's dims, then takes the mean),
/// from the element-wise loss of [`Pi0Model::loss`].
pub fn truncated_mean(elementwise: &Tensor, action_dim: usize) -> Result<Tensor> {
    Ok(elementwise.narrow(2, 0, action_dim)?.mean_all()?)
}

/// The scalar flow-matching loss of `batch`: prefix embedded with differentiable kernels, one
/// joint pass over prefix and suffix, noise and time from the batch or drawn from `rng`.
pub fn flow_matching_loss(model: &Pi0Model, batch: &Batch, rng: &mut impl Rng) -> Result<Tensor> {
    batch.validate(&model.cfg)?;
    let prefix = model.embed_prefix_with(&batch.prefix_inputs()?, Kernels::Differentiable)?;
    let noise = match &batch.noise {
        Some(n) => n.clone(),
        None => sample_noise(rng, batch.actions.dims(), batch.actions.device())?,
    };
    let time = match &batch.time {
        Some(t) => t.clone(),
        None => sample_time(rng, batch.len()),
    };
    let el = model.loss(&prefix, &batch.state, &batch.actions, &noise, &time)?;
    truncated_mean(&el, batch.action_dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn time_lies_in_range_with_the_beta_mean() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let t = sample_time(&mut rng, 200_000);
        assert!(t.iter().all(|&x| (0.001..=1.0).contains(&x)));
        // E[Beta(1.5, 1)] = 1.5/2.5 = 0.6 → E[t] = 0.6·0.999 + 0.001; std of the mean ≈ 5e-4.
        let mean = t.iter().map(|&x| x as f64).sum::<f64>() / t.len() as f64;
        assert!((mean - (0.6 * 0.999 + 0.001)).abs() < 3e-3, "{mean}");
        // P(s ≤ 0.5) = 0.5^1.5.
        let below = t
            .iter()
            .filter(|&&x| x <= (0.5 * 0.999 + 0.001) as f32)
            .count() as f64;
        assert!((below / t.len() as f64 - 0.5f64.powf(1.5)).abs() < 5e-3);
    }

    #[test]
    fn truncation_ignores_padded_dims() -> Result<()> {
        let d = Device::Cpu;
        // Dims 0..2 hold 1.0, the padded dim 2 holds 100.
        let el = Tensor::new(&[[[1f32, 1.0, 100.0], [1.0, 1.0, 100.0]]], &d)?;
        assert_eq!(truncated_mean(&el, 2)?.to_scalar::<f32>()?, 1.0);
        Ok(())
    }
}
