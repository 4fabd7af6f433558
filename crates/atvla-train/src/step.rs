//! One optimiser step: micro-batches with gradient accumulation, the reduction across
//! processes, a guard against non-finite losses and gradients, then AdamW.

use candle_core::DType;
use rand::Rng;

use crate::optim::{AdamW, GradReducer, Grads};
use crate::params::TrainableParams;
use crate::schedule::Schedule;
use atvla::error::{Error, Result};
use atvla::nn::remat::Recomputation;
use atvla::objective::batch::BatchSource;
use atvla::objective::loss::{training_loss, Objectives};
use atvla::Pi0Config;

/// How a step runs.
#[derive(Debug, Clone)]
pub struct StepOptions {
    /// Micro-batches whose mean gradient makes one update (≥ 1).
    pub accumulation: usize,
    /// dtype of the frozen Gemma matrices (the checkpoint's); trainable tensors stay f32.
    pub dtype: DType,
    /// Recompute each joint layer in the backward ([`atvla::nn::remat`]).
    pub recompute: bool,
    /// The objectives besides `L_π0` (eq. training-objective).
    pub objectives: Objectives,
}

impl Default for StepOptions {
    fn default() -> Self {
        Self {
            accumulation: 1,
            dtype: DType::F32,
            recompute: false,
            objectives: Objectives::pi0(),
        }
    }
}

/// What one step did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// The update's number (1 for the first).
    pub step: u64,
    /// Mean loss over the micro-batches (the total of eq. training-objective).
    pub loss: f64,
    /// Mean `L_ag` over the micro-batches that had one.
    pub ag_loss: Option<f64>,
    /// Mean `L_cp` over the micro-batches that had one.
    pub cp_loss: Option<f64>,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub lr: f64,
    /// Data positions of the micro-batches.
    pub positions: Vec<u64>,
}

/// Runs `opts.accumulation` micro-batches from `source`, averages their gradients, reduces them
/// through `reducer` and updates `params` with `opt` at `schedule`'s rate. A non-finite loss
/// or gradient stops before any parameter changes, naming the step and the data position.
#[allow(clippy::too_many_arguments)]
pub fn train_step(
    params: &TrainableParams,
    cfg: &Pi0Config,
    opt: &mut AdamW,
    schedule: &Schedule,
    source: &mut dyn BatchSource,
    reducer: &dyn GradReducer,
    opts: &StepOptions,
    rng: &mut impl Rng,
) -> Result<StepReport> {
    if opts.accumulation == 0 {
        return Err(Error::config("gradient accumulation must be at least 1"));
    }
    let step = opt.step + 1;
    let device = params
        .tensors
        .values()
        .next()
        .map(|t| t.device().clone())
        .ok_or_else(|| Error::input("no parameters"))?;
    let mut acc: Option<Grads> = None;
    let mut loss_sum = 0f64;
    let (mut ag_sum, mut ag_n) = (0f64, 0usize);
    let (mut cp_sum, mut cp_n) = (0f64, 0usize);
    let mut positions = Vec::with_capacity(opts.accumulation);
    for _ in 0..opts.accumulation {
        let pos = source.position();
        positions.push(pos);
        let batch = source.next_batch()?;
        let mut model = params.model(cfg, opts.dtype, &device)?;
        let remat = opts.recompute.then(|| Recomputation {
            vars: opt
                .groups
                .iter()
                .flat_map(|g| g.params.iter().map(|(_, v)| v.clone()))
                .collect(),
            ..Default::default()
        });
        model.recompute = remat.clone();
        let terms = training_loss(&model, &batch, &opts.objectives, rng)?;
        let loss = terms.total;
        let l = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        if let Some(ag) = &terms.ag {
            ag_sum += ag.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            ag_n += 1;
        }
        if let Some(cp) = &terms.cp {
            cp_sum += cp.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            cp_n += 1;
        }
        if !l.is_finite() {
            return Err(Error::input(format!(
                "non-finite loss {l} at step {step}, batch at data position {pos}; \
                 parameters left unchanged"
            )));
        }
        loss_sum += l;
        let mut store = loss.backward()?;
        if let Some(r) = &remat {
            r.sink.drain_into(&mut store)?;
        }
        let g = Grads::from_store(&opt.groups, &store);
        match acc.as_mut() {
            Some(a) => a.accumulate(&g)?,
            None => acc = Some(g),
        }
    }
    let mut grads = acc.ok_or_else(|| Error::internal("no micro-batch ran"))?;
    grads.scale(1.0 / opts.accumulation as f64)?;
    reducer.all_reduce_mean(&mut grads)?;
    let norm = grads.global_norm()?;
    if !norm.is_finite() {
        return Err(Error::input(format!(
            "non-finite gradient norm {norm} at step {step}, batches at data positions \
             {positions:?}; parameters left unchanged"
        )));
    }
    let lr = schedule.lr(opt.step);
    let stats = opt.step(&mut grads, lr)?;
    Ok(StepReport {
        step,
        loss: loss_sum / opts.accumulation as f64,
        ag_loss: (ag_n > 0).then(|| ag_sum / ag_n as f64),
        cp_loss: (cp_n > 0).then(|| cp_sum / cp_n as f64),
        grad_norm: stats.grad_norm,
        lr,
        positions,
    })
}
