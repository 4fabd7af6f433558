//! π0's flow-matching objective, as LeRobot's `PI0Policy.forward` (lerobot 0.6.1
//! `policies/pi0/modeling_pi0.py`) computes it, and AtVLA's objective of eq. training-objective
//! over it (`L_π0 + λ_cp·L_cp + λ_ag·L_ag`, with the crop segment of eq. aug-prefix in the prefix).

use candle_core::{Device, Tensor};
use rand::Rng;

use crate::error::{Error, Result};
use crate::model::box_head::box_loss;
use crate::model::pi0::Pi0Model;
use crate::nn::Kernels;
use crate::objective::batch::Batch;
use crate::objective::grounding::{crop_grounding_loss, grounding_loss, RegionTarget, AG_EPS};
use crate::policy::rollout::action_rows;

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

/// Which objectives of eq. training-objective a step optimises besides `L_π0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Objectives {
    /// `λ_ag` of `L_ag` (eq. ag-loss); 0 leaves it out.
    pub lambda_ag: f64,
    /// `λ_cp` of `L_cp` (`model::box_head`); 0 leaves it out.
    pub lambda_cp: f64,
    /// `λ_ag^c` of the crop-grounding term `L_ag^c`: eq. ag-loss over the crop segment's
    /// patches, `Ω` the crop patches of the row's decisive detail
    /// ([`crate::objective::CropBatch::detail`]); 0 leaves it out. Not in the paper (its
    /// `L_ag` grounds the base view only, and its pretrained towers already attend to a detail
    /// they can see): a from-scratch policy's attention does not find a small detail in the crop
    /// by itself (docs/demo.md).
    pub lambda_ag_crop: f64,
    /// `h`: the near-term action tokens whose attention `L_ag` grounds.
    pub near_term: usize,
}

impl Objectives {
    /// `L_π0` alone (π0's fine-tuning; AtVLA's stages 0 and 1).
    pub fn pi0() -> Self {
        Self {
            lambda_ag: 0.0,
            lambda_cp: 0.0,
            lambda_ag_crop: 0.0,
            near_term: 1,
        }
    }
}

impl Default for Objectives {
    fn default() -> Self {
        Self::pi0()
    }
}

/// The terms of one batch's loss (scalars).
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// `L_π0 + λ_ag·L_ag + λ_cp·L_cp + λ_ag^c·L_ag^c`: what the backward runs on.
    pub total: Tensor,
    pub pi0: Tensor,
    /// `L_ag`, when asked for and the batch has a target.
    pub ag: Option<Tensor>,
    /// `L_ag^c`, when asked for and a row's crop holds its detail.
    pub ag_crop: Option<Tensor>,
    /// `L_cp`, when asked for and the batch has a target.
    pub cp: Option<Tensor>,
}

/// The loss of `batch` under `obj`: the prefix embedded with differentiable kernels (with the
/// batch's crop segment appended, eq. aug-prefix), one joint pass over prefix and suffix, noise
/// and time from the batch or drawn from `rng`; `L_ag` from that pass's attention, `L_cp` from
/// its prefix stream.
pub fn training_loss(
    model: &Pi0Model,
    batch: &Batch,
    obj: &Objectives,
    rng: &mut impl Rng,
) -> Result<LossTerms> {
    batch.validate(&model.cfg)?;
    let mut prefix = model.embed_prefix_with(&batch.prefix_inputs()?, Kernels::Differentiable)?;
    if let Some(c) = batch.crop.as_ref().filter(|c| c.present.iter().any(|&p| p)) {
        let tokens = model.embed_crops_with(&c.images, &c.boxes, Kernels::Differentiable)?;
        prefix = prefix.with_crop_segment(&tokens, &c.present, c.camera)?;
    }
    let noise = match &batch.noise {
        Some(n) => n.clone(),
        None => sample_noise(rng, batch.actions.dims(), batch.actions.device())?,
    };
    let time = match &batch.time {
        Some(t) => t.clone(),
        None => sample_time(rng, batch.len()),
    };
    let has_target = batch.grounding.iter().any(Option::is_some);
    let want_ag = obj.lambda_ag > 0.0 && has_target;
    let want_cp = obj.lambda_cp > 0.0 && has_target;
    let crop_segment = prefix.layout.crops.first().map(|&(_, s, l)| s..s + l);
    let want_ag_crop = obj.lambda_ag_crop > 0.0
        && crop_segment.is_some()
        && batch
            .crop
            .as_ref()
            .is_some_and(|c| c.detail.iter().any(Option::is_some));
    if (want_ag || want_ag_crop) && (obj.near_term == 0 || obj.near_term > model.cfg.action_horizon)
    {
        return Err(Error::config(format!(
            "L_ag over the first {} action tokens: must be 1..={} (the horizon)",
            obj.near_term, model.cfg.action_horizon
        )));
    }
    let pass = model.training_pass(
        &prefix,
        &batch.state,
        &batch.actions,
        &noise,
        &time,
        want_ag || want_ag_crop,
    )?;
    let pi0 = truncated_mean(&pass.elementwise, batch.action_dim)?;
    let mut total = pi0.clone();
    // The suffix is [state; actions]: π0's one state token, then the action tokens.
    let rows = action_rows(prefix.embs.dim(1)?, 1, obj.near_term);
    let probs = pass.probs.unwrap_or_default();
    let ag = if want_ag {
        let layout = &prefix.layout;
        grounding_loss(
            &probs,
            rows.clone(),
            &batch.grounding,
            |c| layout.patch_range(c),
            AG_EPS,
        )?
    } else {
        None
    };
    let ag_crop = match (want_ag_crop, &batch.crop, crop_segment) {
        (true, Some(c), Some(cols)) => crop_grounding_loss(&probs, rows, &c.detail, cols, AG_EPS)?,
        _ => None,
    };
    if let Some(a) = &ag_crop {
        total = (total + (a.to_dtype(pi0.dtype())? * obj.lambda_ag_crop)?)?;
    }
    if let Some(a) = &ag {
        total = (total + (a.to_dtype(pi0.dtype())? * obj.lambda_ag)?)?;
    }
    let cp = if want_cp {
        let hidden = pass
            .prefix_hidden
            .ok_or_else(|| Error::internal("the training pass lost the prefix stream"))?;
        Some(box_term(
            &model.predict_box(&prefix, &hidden)?,
            &batch.grounding,
        )?)
    } else {
        None
    };
    if let Some(c) = &cp {
        total = (total + (c.to_dtype(pi0.dtype())? * obj.lambda_cp)?)?;
    }
    Ok(LossTerms {
        total,
        pi0,
        ag,
        ag_crop,
        cp,
    })
}

/// `L_cp` over the rows with a target: the mean of [`box_loss`] of `pred` (`[B, 4]`).
fn box_term(pred: &Tensor, targets: &[Option<RegionTarget>]) -> Result<Tensor> {
    let mut rows = Vec::new();
    let mut boxes = Vec::new();
    for (i, t) in targets.iter().enumerate() {
        if let Some(t) = t {
            rows.push(i as u32);
            boxes.extend(t.box_normalized);
        }
    }
    let n = rows.len();
    let sel = Tensor::from_vec(rows, (n,), pred.device())?;
    let target = Tensor::from_vec(boxes, (n, 4), pred.device())?.to_dtype(pred.dtype())?;
    Ok(box_loss(&pred.index_select(&sel, 0)?, &target)?.mean_all()?)
}

/// The scalar flow-matching loss `L_π0` of `batch` ([`training_loss`] without `L_ag`).
pub fn flow_matching_loss(model: &Pi0Model, batch: &Batch, rng: &mut impl Rng) -> Result<Tensor> {
    Ok(training_loss(model, batch, &Objectives::pi0(), rng)?.total)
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
