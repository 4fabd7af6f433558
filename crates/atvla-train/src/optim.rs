//! AdamW with parameter groups, global-norm clipping, gradient accumulation, and the one
//! interface through which gradients are reduced across processes.
//!
//! candle-nn's `AdamW` (`candle-nn/src/optim.rs`) has one parameter set and no clipping; this
//! one follows PyTorch's `torch.optim.AdamW` update (as LeRobot trains PI0) per group.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use rayon::prelude::*;

use atvla::error::{Error, Result};

/// Trainable tensors that share a learning-rate multiplier and a weight decay.
#[derive(Debug, Clone)]
pub struct ParamGroup {
    pub name: String,
    /// `(key, var)`: keys are the checkpoint's parameter names.
    pub params: Vec<(String, Var)>,
    /// Multiplies the schedule's rate for this group.
    pub lr_scale: f64,
    pub weight_decay: f64,
}

/// AdamW's constants (per-group decay lives in [`ParamGroup`]).
#[derive(Debug, Clone, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Clip the global gradient norm to this value (PyTorch `clip_grad_norm_`); `None`: off.
    pub max_grad_norm: Option<f64>,
}

impl AdamWConfig {
    /// LeRobot PI0's optimiser preset: betas (0.9, 0.95), eps 1e-8, clip 1.0 (decay 0.01 in
    /// the groups).
    pub fn lerobot_pi0() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            max_grad_norm: Some(1.0),
        }
    }
}

/// One gradient (or none) per parameter, in the optimiser's group order.
#[derive(Debug, Clone)]
pub struct Grads(pub Vec<Vec<Option<Tensor>>>);

impl Grads {
    /// Picks the groups' gradients out of a backward pass, detached (candle's gradients carry
    /// op history that would keep the forward graph alive).
    pub fn from_store(groups: &[ParamGroup], store: &GradStore) -> Self {
        Grads(
            groups
                .iter()
                .map(|g| {
                    g.params
                        .iter()
                        .map(|(_, v)| store.get(v.as_tensor()).map(Tensor::detach))
                        .collect()
                })
                .collect(),
        )
    }

    /// Adds `other` (a later micro-batch) into `self`.
    pub fn accumulate(&mut self, other: &Grads) -> Result<()> {
        if self.0.len() != other.0.len() {
            return Err(Error::internal(
                "gradient accumulation: group count differs",
            ));
        }
        for (a, b) in self.0.iter_mut().zip(&other.0) {
            if a.len() != b.len() {
                return Err(Error::internal("gradient accumulation: group size differs"));
            }
            // One tensor per task: the sums do not depend on the thread count.
            a.par_iter_mut()
                .zip(b.par_iter())
                .try_for_each(|(x, y)| -> Result<()> {
                    *x = match (x.take(), y) {
                        (Some(x), Some(y)) => Some((x + y)?),
                        (None, Some(y)) => Some(y.clone()),
                        (x, None) => x,
                    };
                    Ok(())
                })?;
        }
        Ok(())
    }

    /// Multiplies every gradient by `c` (`1/n` after accumulating `n` micro-batches).
    pub fn scale(&mut self, c: f64) -> Result<()> {
        // `x·1 + 0` only turns −0 into +0, which no update can tell apart (AdamW reads `g` as
        // `g·(1 − β₁) + 0` and `g²`): a mean over one micro-batch costs nothing.
        if c == 1.0 {
            return Ok(());
        }
        for g in self.0.iter_mut().flatten().flatten() {
            *g = (&*g * c)?;
        }
        Ok(())
    }

    /// `‖g‖₂` over every gradient, summed in f64.
    pub fn global_norm(&self) -> Result<f64> {
        let tensors: Vec<&Tensor> = self.0.iter().flatten().flatten().collect();
        // Each tensor's sum of squares on its own thread; added in order, so the result does
        // not depend on the thread count.
        let sums = tensors
            .par_iter()
            .map(|g| squared_sum(g))
            .collect::<Result<Vec<f64>>>()?;
        Ok(sums.iter().fold(0f64, |a, &b| a + b).sqrt())
    }

    /// Scales the gradients so that their global norm is at most `max` (PyTorch
    /// `clip_grad_norm_`: coefficient `max/(‖g‖+1e-6)`, clamped to 1). Returns the norm before
    /// clipping.
    pub fn clip_global_norm(&mut self, max: f64) -> Result<f64> {
        let norm = self.global_norm()?;
        self.clip_with_norm(max, norm)?;
        Ok(norm)
    }

    /// [`Self::clip_global_norm`] given the norm [`Self::global_norm`] already returned.
    fn clip_with_norm(&mut self, max: f64, norm: f64) -> Result<()> {
        let coef = max / (norm + 1e-6);
        if coef < 1.0 {
            self.scale(coef)?;
        }
        Ok(())
    }
}

/// `Σ x²` in f64, in element order: what `x.to_dtype(F64).sqr().sum_all()` computes (candle's
/// contiguous sum runs in order from 0), without its two full-size temporaries for f32 CPU
/// tensors.
fn squared_sum(g: &Tensor) -> Result<f64> {
    let fused = F32View::of(g).map(|x| {
        x.values().iter().fold(0f64, |s, &v| {
            let d = f64::from(v);
            s + d * d
        })
    });
    match fused {
        Some(s) => Ok(s),
        None => Ok(g
            .to_dtype(candle_core::DType::F64)?
            .sqr()?
            .sum_all()?
            .to_scalar::<f64>()?),
    }
}

/// A contiguous f32 CPU tensor's values, borrowed in place (`None` for other tensors).
struct F32View<'a> {
    storage: candle_core::StorageRef<'a>,
    range: std::ops::Range<usize>,
}

impl<'a> F32View<'a> {
    fn of(t: &'a Tensor) -> Option<Self> {
        let (storage, layout) = t.storage_and_layout();
        let (a, b) = layout.contiguous_offsets()?;
        matches!(
            &*storage,
            candle_core::Storage::Cpu(candle_core::CpuStorage::F32(_))
        )
        .then_some(Self {
            storage,
            range: a..b,
        })
    }

    fn values(&self) -> &[f32] {
        match &*self.storage {
            candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => &v[self.range.clone()],
            _ => &[],
        }
    }
}

/// How the gradients of one step become the same mean gradient on every process. The trainer
/// calls only this, so a multi-GPU backend (an NCCL all-reduce) plugs in here.
pub trait GradReducer {
    /// Replaces each gradient by its mean over all processes.
    fn all_reduce_mean(&self, grads: &mut Grads) -> Result<()>;
    /// How many processes take part.
    fn world_size(&self) -> usize;
}

/// One process: the reduction is the identity.
#[derive(Debug, Clone, Copy, Default)]
pub struct SingleProcess;

impl GradReducer for SingleProcess {
    fn all_reduce_mean(&self, _grads: &mut Grads) -> Result<()> {
        Ok(())
    }
    fn world_size(&self) -> usize {
        1
    }
}

/// First and second moments of one parameter.
#[derive(Debug, Clone)]
pub struct Moments {
    pub m: Tensor,
    pub v: Tensor,
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// The base learning rate used (before each group's multiplier).
    pub lr: f64,
}

/// AdamW over parameter groups.
#[derive(Debug)]
pub struct AdamW {
    pub cfg: AdamWConfig,
    pub groups: Vec<ParamGroup>,
    /// Moments per parameter, created at the first update that sees its gradient.
    pub moments: Vec<Vec<Option<Moments>>>,
    /// Updates taken so far (PyTorch's `step`, shared by all parameters here).
    pub step: u64,
}

impl AdamW {
    pub fn new(cfg: AdamWConfig, groups: Vec<ParamGroup>) -> Result<Self> {
        if !(0.0..1.0).contains(&cfg.beta1) || !(0.0..1.0).contains(&cfg.beta2) {
            return Err(Error::config(format!(
                "AdamW: betas must lie in [0, 1), got ({}, {})",
                cfg.beta1, cfg.beta2
            )));
        }
        if cfg.eps <= 0.0 {
            return Err(Error::config(format!(
                "AdamW: eps must be > 0, got {}",
                cfg.eps
            )));
        }
        let moments = groups.iter().map(|g| vec![None; g.params.len()]).collect();
        Ok(Self {
            cfg,
            groups,
            moments,
            step: 0,
        })
    }

    /// One update with base rate `lr`: clips `grads` if configured, then per parameter with a
    /// gradient `θ ← θ(1 − η·λ)`, `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
    /// `θ ← θ − (η/(1−β₁ᵗ))·m/(√v/√(1−β₂ᵗ) + ε)` (PyTorch `_single_tensor_adamw`), with
    /// `η = lr·lr_scale`. Parameters without a gradient are left untouched.
    pub fn step(&mut self, grads: &mut Grads, lr: f64) -> Result<StepStats> {
        let norm = grads.global_norm()?;
        self.step_with_norm(grads, lr, norm)
    }

    /// [`Self::step`] given `grads.global_norm()`, for a caller that has computed it already
    /// (the trainer checks it first, to name the batches of a non-finite step).
    pub fn step_with_norm(
        &mut self,
        grads: &mut Grads,
        lr: f64,
        grad_norm: f64,
    ) -> Result<StepStats> {
        if grads.0.len() != self.groups.len() {
            return Err(Error::internal("AdamW: gradients do not match the groups"));
        }
        if let Some(max) = self.cfg.max_grad_norm {
            grads.clip_with_norm(max, grad_norm)?;
        }
        if !grad_norm.is_finite() {
            return Err(Error::input(format!(
                "AdamW: the gradient norm is {grad_norm} at update {}; parameters left unchanged",
                self.step + 1
            )));
        }
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(t);
        let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
        for ((group, gs), ms) in self.groups.iter().zip(&grads.0).zip(&mut self.moments) {
            if gs.len() != group.params.len() {
                return Err(Error::internal("AdamW: gradients do not match a group"));
            }
            let eta = lr * group.lr_scale;
            let u = Update {
                b1,
                b2,
                eps: self.cfg.eps,
                eta,
                weight_decay: group.weight_decay,
                bc1,
                bc2_sqrt,
            };
            let k = u.coefficients();
            for (((_, var), g), mom) in group.params.iter().zip(gs).zip(ms.iter_mut()) {
                let Some(g) = g else { continue };
                let g = g.detach().to_dtype(var.dtype())?;
                let theta = var.as_tensor().detach();
                let (th, m) = match fused_update(&theta, mom.as_ref(), &g, &k)? {
                    Some((th, m, v)) => (th, Moments { m, v }),
                    None => u.op_by_op(&theta, mom.take(), &g)?,
                };
                var.set(&th)?;
                *mom = Some(m);
            }
        }
        Ok(StepStats { grad_norm, lr })
    }
}

/// One AdamW update's scalars: β₁, β₂, ε, the group's η and λ, and the bias corrections
/// `1 − β₁ᵗ` and `√(1 − β₂ᵗ)`.
struct Update {
    b1: f64,
    b2: f64,
    eps: f64,
    eta: f64,
    weight_decay: f64,
    bc1: f64,
    bc2_sqrt: f64,
}

impl Update {
    /// The scalars as candle's scalar ops round them for an f32 tensor.
    fn coefficients(&self) -> Coefficients {
        Coefficients {
            b1: self.b1 as f32,
            one_minus_b1: (1.0 - self.b1) as f32,
            b2: self.b2 as f32,
            one_minus_b2: (1.0 - self.b2) as f32,
            decay: (1.0 - self.eta * self.weight_decay) as f32,
            inv_bc2_sqrt: (1.0 / self.bc2_sqrt) as f32,
            eps: self.eps as f32,
            step: (self.eta / self.bc1) as f32,
        }
    }

    /// PyTorch's AdamW update from candle ops (any dtype and device): `(θ', (m', v'))`.
    fn op_by_op(
        &self,
        theta: &Tensor,
        prev: Option<Moments>,
        g: &Tensor,
    ) -> Result<(Tensor, Moments)> {
        let prev = match prev {
            Some(p) => p,
            None => Moments {
                m: theta.zeros_like()?,
                v: theta.zeros_like()?,
            },
        };
        let (b1, b2) = (self.b1, self.b2);
        let m = ((&prev.m * b1)? + (g * (1.0 - b1))?)?;
        let v = ((&prev.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
        let decayed = (theta * (1.0 - self.eta * self.weight_decay))?;
        let denom = ((v.sqrt()? / self.bc2_sqrt)? + self.eps)?;
        let upd = ((&m / denom)? * (self.eta / self.bc1))?;
        Ok(((decayed - upd)?, Moments { m, v }))
    }
}

/// The scalars of one AdamW update, as candle's scalar ops round them (f64 → the tensor's f32).
struct Coefficients {
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    /// `1 − η·λ`.
    decay: f32,
    /// `1 / √(1 − β₂ᵗ)`.
    inv_bc2_sqrt: f32,
    eps: f32,
    /// `η / (1 − β₁ᵗ)`.
    step: f32,
}

/// Elements per parallel chunk of [`fused_update`].
const UPDATE_CHUNK: usize = 1 << 14;

/// One AdamW update of a contiguous f32 CPU parameter in one pass over `(θ, m, v, g)`, on the
/// thread pool: `(θ', m', v')`, or `None` for other tensors (the op-by-op form then runs).
///
/// The arithmetic is the op-by-op form's, operation for operation — candle's `x * c` and
/// `x / c` by a scalar are `affine` (`x·c + 0`, `x·(1/c) + 0`) and `x + c` is `x·1 + c`, each
/// rounded to f32 — so the result has the same bits (`fused_update_equals_the_op_by_op_form`).
/// The op-by-op form allocates eleven full-size temporaries and runs on one thread while the
/// row shards wait: with the gradient norm, four fifths of the training thread's samples in a
/// demo-size run (`perf`, 2 shards).
fn fused_update(
    theta: &Tensor,
    prev: Option<&Moments>,
    g: &Tensor,
    k: &Coefficients,
) -> Result<Option<(Tensor, Tensor, Tensor)>> {
    if theta.dims() != g.dims() {
        return Ok(None);
    }
    let n = theta.elem_count();
    let zeros;
    let (pm, pv) = match prev {
        Some(p) => (p.m.clone(), p.v.clone()),
        None => {
            zeros = theta.zeros_like()?;
            (zeros.clone(), zeros)
        }
    };
    let views = [theta, &pm, &pv, g].map(F32View::of);
    let [Some(th), Some(pm), Some(pv), Some(g)] = &views else {
        return Ok(None);
    };
    let (th, pm, pv, g) = (th.values(), pm.values(), pv.values(), g.values());
    if [th.len(), pm.len(), pv.len(), g.len()] != [n; 4] {
        return Ok(None);
    }
    let mut out = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    out.0
        .par_chunks_mut(UPDATE_CHUNK)
        .zip(out.1.par_chunks_mut(UPDATE_CHUNK))
        .zip(out.2.par_chunks_mut(UPDATE_CHUNK))
        .enumerate()
        .for_each(|(c, ((to, mo), vo))| {
            let r = c * UPDATE_CHUNK..(c * UPDATE_CHUNK + to.len());
            let src = (&th[r.clone()], &pm[r.clone()], &pv[r.clone()], &g[r]);
            update_chunk(src, (to, mo, vo), k);
        });
    let (shape, dev) = (theta.shape(), theta.device());
    Ok(Some((
        Tensor::from_vec(out.0, shape, dev)?,
        Tensor::from_vec(out.1, shape, dev)?,
        Tensor::from_vec(out.2, shape, dev)?,
    )))
}

/// [`fused_update`] over one chunk; `+ 0.0` where candle's `affine` adds its zero offset (it
/// turns a −0 into +0, so it is not dropped).
#[inline(always)]
fn update_chunk(
    (th, pm, pv, g): (&[f32], &[f32], &[f32], &[f32]),
    (to, mo, vo): (&mut [f32], &mut [f32], &mut [f32]),
    k: &Coefficients,
) {
    for i in 0..to.len() {
        let gi = g[i];
        let m = (pm[i] * k.b1 + 0.0) + (gi * k.one_minus_b1 + 0.0);
        let v = (pv[i] * k.b2 + 0.0) + ((gi * gi) * k.one_minus_b2 + 0.0);
        let decayed = th[i] * k.decay + 0.0;
        let denom = (v.sqrt() * k.inv_bc2_sqrt + 0.0) * 1.0 + k.eps;
        let upd = (m / denom) * k.step + 0.0;
        to[i] = decayed - upd;
        mo[i] = m;
        vo[i] = v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// Scalar float64 AdamW, written from PyTorch's documented algorithm.
    struct Hyper {
        lr: f64,
        b1: f64,
        b2: f64,
        eps: f64,
        wd: f64,
    }

    fn reference(theta: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64], t: i32, h: &Hyper) {
        for (((th, m), v), &g) in theta.iter_mut().zip(m).zip(v).zip(g) {
            *th *= 1.0 - h.lr * h.wd;
            *m = h.b1 * *m + (1.0 - h.b1) * g;
            *v = h.b2 * *v + (1.0 - h.b2) * g * g;
            let mhat = *m / (1.0 - h.b1.powi(t));
            let vhat = *v / (1.0 - h.b2.powi(t));
            *th -= h.lr * mhat / (vhat.sqrt() + h.eps);
        }
    }

    fn grads_of(vals: &[Vec<f64>]) -> Grads {
        Grads(vec![vals
            .iter()
            .map(|g| Some(Tensor::new(g.as_slice(), &Device::Cpu).unwrap()))
            .collect()])
    }

    #[test]
    fn matches_float64_reference_over_steps() -> Result<()> {
        let init = vec![vec![0.5f64, -1.0, 2.0], vec![0.1, 0.0]];
        let vars: Vec<Var> = init
            .iter()
            .map(|x| Var::from_tensor(&Tensor::new(x.as_slice(), &Device::Cpu)?))
            .collect::<candle_core::Result<_>>()?;
        let group = ParamGroup {
            name: "all".into(),
            params: vars
                .iter()
                .enumerate()
                .map(|(i, v)| (format!("p{i}"), v.clone()))
                .collect(),
            lr_scale: 0.5,
            weight_decay: 0.01,
        };
        let cfg = AdamWConfig {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            max_grad_norm: None,
        };
        let mut opt = AdamW::new(cfg, vec![group])?;
        let mut theta = init.clone();
        let mut m: Vec<Vec<f64>> = init.iter().map(|x| vec![0.0; x.len()]).collect();
        let mut v = m.clone();
        for t in 1..=5 {
            let g: Vec<Vec<f64>> = theta
                .iter()
                .map(|x| x.iter().map(|&a| 2.0 * a - 0.3 * t as f64).collect())
                .collect();
            let lr = 1e-2 * t as f64;
            opt.step(&mut grads_of(&g), lr)?;
            let h = Hyper {
                lr: lr * 0.5,
                b1: 0.9,
                b2: 0.95,
                eps: 1e-8,
                wd: 0.01,
            };
            for (((th, m), v), g) in theta.iter_mut().zip(&mut m).zip(&mut v).zip(&g) {
                reference(th, m, v, g, t, &h);
            }
        }
        for (var, want) in vars.iter().zip(&theta) {
            let got = var.as_tensor().to_vec1::<f64>()?;
            for (a, b) in got.iter().zip(want) {
                assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
            }
        }
        Ok(())
    }

    /// The one-pass update is the op-by-op form bit for bit, over chunk boundaries, with and
    /// without moments, with signed zeros and a zero gradient; and so is the fused norm.
    #[test]
    fn fused_update_equals_the_op_by_op_form() -> Result<()> {
        let d = Device::Cpu;
        let n = 2 * UPDATE_CHUNK + 37;
        let wave =
            |k: f32, a: f32| -> Vec<f32> { (0..n).map(|i| a * ((i as f32) * k).sin()).collect() };
        let mut th = wave(0.37, 1.5);
        th[0] = -0.0;
        th[1] = 0.0;
        let mut g = wave(0.11, 0.02);
        g[0] = 0.0;
        g[2] = -0.0;
        let theta = Tensor::from_vec(th, n, &d)?;
        let g = Tensor::from_vec(g, n, &d)?;
        let v0: Vec<f32> = wave(0.05, 1e-3).iter().map(|x| x * x).collect();
        let prev = Moments {
            m: Tensor::from_vec(wave(0.07, 0.01), n, &d)?,
            v: Tensor::from_vec(v0, n, &d)?,
        };
        let u = Update {
            b1: 0.9,
            b2: 0.95,
            eps: 1e-8,
            eta: 2.5e-4,
            weight_decay: 0.01,
            bc1: 1.0 - 0.9f64.powi(3),
            bc2_sqrt: (1.0 - 0.95f64.powi(3)).sqrt(),
        };
        let bits = |t: &Tensor| -> Result<Vec<u32>> {
            Ok(t.to_vec1::<f32>()?.iter().map(|x| x.to_bits()).collect())
        };
        for p in [Some(prev), None] {
            let (want, wm) = u.op_by_op(&theta, p.clone(), &g)?;
            let (got, gm, gv) = fused_update(&theta, p.as_ref(), &g, &u.coefficients())?
                .expect("an f32 CPU tensor takes the fused path");
            assert_eq!(bits(&got)?, bits(&want)?);
            assert_eq!(bits(&gm)?, bits(&wm.m)?);
            assert_eq!(bits(&gv)?, bits(&wm.v)?);
        }
        let want = g
            .to_dtype(DType::F64)?
            .sqr()?
            .sum_all()?
            .to_scalar::<f64>()?;
        assert_eq!(squared_sum(&g)?.to_bits(), want.to_bits());
        // Other dtypes take the op-by-op path.
        assert!(fused_update(
            &theta.to_dtype(DType::F64)?,
            None,
            &g.to_dtype(DType::F64)?,
            &u.coefficients()
        )?
        .is_none());
        Ok(())
    }

    #[test]
    fn clipping_scales_to_the_max_norm_and_reports_the_raw_norm() -> Result<()> {
        let mut g = grads_of(&[vec![3.0, 0.0], vec![4.0]]);
        let n = g.clip_global_norm(1.0)?;
        assert!((n - 5.0).abs() < 1e-12);
        assert!((g.global_norm()? - 5.0 / (5.0 + 1e-6)).abs() < 1e-12);
        // Below the limit: untouched.
        let mut small = grads_of(&[vec![0.3, 0.4]]);
        small.clip_global_norm(1.0)?;
        let got = small.0[0][0]
            .as_ref()
            .map(|t| t.to_vec1::<f64>())
            .transpose()?;
        assert_eq!(got, Some(vec![0.3, 0.4]));
        Ok(())
    }

    #[test]
    fn accumulation_then_mean_equals_the_mean_gradient() -> Result<()> {
        let mut acc = grads_of(&[vec![1.0, 2.0]]);
        acc.accumulate(&grads_of(&[vec![3.0, -2.0]]))?;
        acc.scale(0.5)?;
        let got = acc.0[0][0]
            .as_ref()
            .map(|t| t.to_vec1::<f64>())
            .transpose()?;
        assert_eq!(got, Some(vec![2.0, 0.0]));
        Ok(())
    }

    #[test]
    fn parameters_without_gradient_do_not_move_and_nan_stops() -> Result<()> {
        let a = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &Device::Cpu)?)?;
        let b = Var::from_tensor(&Tensor::new(&[3f32], &Device::Cpu)?)?;
        let group = ParamGroup {
            name: "g".into(),
            params: vec![("a".into(), a.clone()), ("b".into(), b.clone())],
            lr_scale: 1.0,
            weight_decay: 0.01,
        };
        let mut opt = AdamW::new(AdamWConfig::lerobot_pi0(), vec![group])?;
        let ga = Tensor::new(&[0.5f32, -0.5], &Device::Cpu)?;
        opt.step(&mut Grads(vec![vec![Some(ga), None]]), 1e-3)?;
        assert_eq!(b.as_tensor().to_vec1::<f32>()?, vec![3.0]);
        assert_ne!(a.as_tensor().to_vec1::<f32>()?, vec![1.0, 2.0]);
        let before = a.as_tensor().to_vec1::<f32>()?;
        let bad = Tensor::new(&[f32::NAN, 0.0], &Device::Cpu)?.to_dtype(DType::F32)?;
        let e = opt
            .step(&mut Grads(vec![vec![Some(bad), None]]), 1e-3)
            .err();
        assert!(e.is_some_and(|e| e.to_string().contains("NaN")));
        assert_eq!(a.as_tensor().to_vec1::<f32>()?, before);
        Ok(())
    }
}
