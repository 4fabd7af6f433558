//! π0's sampler: Euler integration of the flow-matching ODE from noise at `t = 1` to actions at
//! `t = 0` in `N` steps, `x ← x + dt·v_θ(x, t)` with `dt = −1/N` (openpi `Pi0.sample_actions`;
//! LeRobot `PI0Pytorch.sample_actions`). Convention of both: t = 1 is noise, t = 0 is data.

use candle_core::{DType, Device, Tensor};

use crate::error::Result;

/// Per-step trace of the sampler (for parity tests and diagnostics).
#[derive(Debug, Clone, Default)]
pub struct SampleTrace {
    pub x_t: Vec<Tensor>,
    pub t: Vec<f32>,
    pub v_t: Vec<Tensor>,
}

#[derive(Debug, Clone, Default)]
pub struct SampleOptions {
    /// 0-based Euler steps whose attention probabilities are captured.
    pub capture_steps: Vec<usize>,
    pub trace: bool,
}

pub struct SampleOutput {
    /// `[B·groups, H, A]`: the actions `x_0`.
    pub actions: Tensor,
    pub trace: Option<SampleTrace>,
    /// (step, per-layer head-mean `[Bq, S_suffix, S_prefix + S_suffix]`) for each captured step.
    pub probs: Vec<(usize, Vec<Tensor>)>,
}

/// The time of Euler step `step` of `n`: LeRobot's `time = 1 + step·dt` in f64, then f32.
pub fn euler_time(step: usize, n: usize) -> f32 {
    (1.0 + step as f64 * euler_dt(n)) as f32
}

/// `dt = −1/N`.
pub fn euler_dt(n: usize) -> f64 {
    -1.0 / n as f64
}

/// `N` Euler steps from `noise`. `velocity(x_t, t, capture)` returns `v_θ(x_t, t)` and, when
/// `capture` is set, that step's attention probabilities.
pub fn euler<F>(
    noise: &Tensor,
    n: usize,
    opts: &SampleOptions,
    mut velocity: F,
) -> Result<SampleOutput>
where
    F: FnMut(&Tensor, f32, bool) -> Result<(Tensor, Option<Vec<Tensor>>)>,
{
    let dt = euler_dt(n);
    let mut x = noise.to_dtype(DType::F32)?;
    let mut trace = opts.trace.then(SampleTrace::default);
    let mut probs = Vec::new();
    for step in 0..n {
        let t = euler_time(step, n);
        let (v, p) = velocity(&x, t, opts.capture_steps.contains(&step))?;
        if let Some(tr) = trace.as_mut() {
            tr.x_t.push(x.clone());
            tr.t.push(t);
            tr.v_t.push(v.clone());
        }
        if let Some(p) = p {
            probs.push((step, p));
        }
        x = (x + (v * dt)?)?;
    }
    Ok(SampleOutput {
        actions: x,
        trace,
        probs,
    })
}

/// Standard-normal f32 noise `ε` of `shape` from a seeded generator, on `device`.
pub fn gaussian_noise(shape: &[usize], seed: u64, device: &Device) -> Result<Tensor> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_times_run_from_one_down() {
        let t: Vec<f32> = (0..10).map(|s| euler_time(s, 10)).collect();
        assert_eq!(t[0], 1.0);
        assert!((t[9] - 0.1).abs() < 1e-7);
    }

    /// `dx/dt = v` constant: N Euler steps from `t = 1` to `0` land exactly on `x − v`.
    #[test]
    fn constant_field_is_integrated_exactly() -> Result<()> {
        let x0 = Tensor::new(&[[[1f32, -2.0]]], &Device::Cpu)?;
        let v = Tensor::new(&[[[0.5f32, 0.25]]], &Device::Cpu)?;
        let opts = SampleOptions {
            capture_steps: vec![3],
            trace: true,
        };
        let out = euler(&x0, 8, &opts, |_, _, cap| {
            Ok((v.clone(), cap.then(|| vec![v.clone()])))
        })?;
        let got = out.actions.flatten_all()?.to_vec1::<f32>()?;
        assert!(
            (got[0] - 0.5).abs() < 1e-6 && (got[1] + 2.25).abs() < 1e-6,
            "{got:?}"
        );
        assert_eq!(out.trace.map(|t| t.t.len()), Some(8));
        assert_eq!(out.probs.iter().map(|p| p.0).collect::<Vec<_>>(), vec![3]);
        Ok(())
    }
}
