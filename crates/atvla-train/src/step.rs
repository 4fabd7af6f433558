//! One optimiser step: micro-batches with gradient accumulation, the reduction across
//! processes, a guard against non-finite losses and gradients, then AdamW.

use candle_core::{DType, Device};
use rand::Rng;

use crate::optim::{AdamW, GradReducer, Grads};
use crate::params::TrainableParams;
use crate::schedule::Schedule;
use atvla::error::{Error, Result};
use atvla::nn::remat::Recomputation;
use atvla::objective::batch::{Batch, BatchSource};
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
    let mut sums = LossSums::default();
    let mut positions = Vec::with_capacity(opts.accumulation);
    let ctx = MicroContext {
        params,
        cfg,
        opt,
        opts,
        device: &device,
        step,
    };
    for _ in 0..opts.accumulation {
        let pos = source.position();
        positions.push(pos);
        let batch = source.next_batch()?;
        sums.add(micro_batch(&ctx, &batch, pos, rng, &mut acc)?);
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
        loss: sums.total / opts.accumulation as f64,
        ag_loss: LossSums::mean(sums.ag),
        cp_loss: LossSums::mean(sums.cp),
        grad_norm: stats.grad_norm,
        lr,
        positions,
    })
}

/// What every micro-batch of one step reads.
struct MicroContext<'a> {
    params: &'a TrainableParams,
    cfg: &'a Pi0Config,
    opt: &'a AdamW,
    opts: &'a StepOptions,
    device: &'a Device,
    /// The update's number (for the error of a non-finite loss).
    step: u64,
}

/// One micro-batch's losses as f64: the total of eq. training-objective, `L_ag` and `L_cp`
/// when the batch had them.
struct MicroLosses {
    total: f64,
    ag: Option<f64>,
    cp: Option<f64>,
}

/// The micro-batches' loss sums, in micro-batch order, with how many had `L_ag` and `L_cp`.
#[derive(Default)]
struct LossSums {
    total: f64,
    ag: (f64, usize),
    cp: (f64, usize),
}

impl LossSums {
    fn add(&mut self, l: MicroLosses) {
        self.total += l.total;
        for (sum, term) in [(&mut self.ag, l.ag), (&mut self.cp, l.cp)] {
            if let Some(v) = term {
                sum.0 += v;
                sum.1 += 1;
            }
        }
    }

    /// The mean of a term over the micro-batches that had it.
    fn mean((sum, n): (f64, usize)) -> Option<f64> {
        (n > 0).then(|| sum / n as f64)
    }
}

/// The recomputation of a training forward ([`atvla::nn::remat`]): every trainable `Var` of
/// `opt`'s groups and a fresh gradient sink.
fn recomputation(opt: &AdamW) -> Recomputation {
    Recomputation {
        vars: opt
            .groups
            .iter()
            .flat_map(|g| g.params.iter().map(|(_, v)| v.clone()))
            .collect(),
        ..Default::default()
    }
}

/// One micro-batch (`batch`, read at data position `pos`): the model over the current
/// parameters, the loss and its backward, the gradients added to `acc`. A non-finite loss
/// stops before the backward.
fn micro_batch(
    ctx: &MicroContext<'_>,
    batch: &Batch,
    pos: u64,
    rng: &mut impl Rng,
    acc: &mut Option<Grads>,
) -> Result<MicroLosses> {
    let (opt, opts, step) = (ctx.opt, ctx.opts, ctx.step);
    let mut model = ctx.params.model(ctx.cfg, opts.dtype, ctx.device)?;
    let remat = opts.recompute.then(|| recomputation(opt));
    model.recompute = remat.clone();
    let terms = training_loss(&model, batch, &opts.objectives, rng)?;
    let loss = terms.total;
    let l = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    let ag = match &terms.ag {
        Some(ag) => Some(ag.to_dtype(DType::F64)?.to_scalar::<f64>()?),
        None => None,
    };
    let cp = match &terms.cp {
        Some(cp) => Some(cp.to_dtype(DType::F64)?.to_scalar::<f64>()?),
        None => None,
    };
    if !l.is_finite() {
        return Err(Error::input(format!(
            "non-finite loss {l} at step {step}, batch at data position {pos}; \
             parameters left unchanged"
        )));
    }
    let mut store = loss.backward()?;
    if let Some(r) = &remat {
        r.sink.drain_into(&mut store)?;
    }
    let g = Grads::from_store(&opt.groups, &store);
    match acc.as_mut() {
        Some(a) => a.accumulate(&g)?,
        None => *acc = Some(g),
    }
    Ok(MicroLosses { total: l, ag, cp })
}
