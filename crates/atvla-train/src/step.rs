//! One optimiser step: micro-batches with gradient accumulation, the reduction across
//! processes, a guard against non-finite losses and gradients, then AdamW.

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};

use crate::optim::{AdamW, GradReducer, Grads};
use crate::params::TrainableParams;
use crate::schedule::Schedule;
use atvla::error::{Error, Result};
use atvla::nn::remat::Recomputation;
use atvla::objective::batch::{Batch, BatchSource};
use atvla::objective::loss::{sample_noise, sample_time, training_loss, LossTerms, Objectives};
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
    /// Row shards of each micro-batch computed concurrently, each on its own slice of the
    /// compute threads (1: the whole micro-batch at once). Small models' products are too
    /// small to split across threads; their rows are not. The update is the unsharded one up
    /// to float rounding (each shard's loss is weighted by its share of each term's rows); the
    /// activations of `shards` shards are alive at once.
    pub shards: usize,
}

impl Default for StepOptions {
    fn default() -> Self {
        Self {
            accumulation: 1,
            dtype: DType::F32,
            recompute: false,
            objectives: Objectives::pi0(),
            shards: 1,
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
    /// Mean crop-grounding `L_ag^c` over the micro-batches that had one.
    pub ag_crop_loss: Option<f64>,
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
    let stats = opt.step_with_norm(&mut grads, lr, norm)?;
    Ok(StepReport {
        step,
        loss: sums.total / opts.accumulation as f64,
        ag_loss: LossSums::mean(sums.ag),
        cp_loss: LossSums::mean(sums.cp),
        ag_crop_loss: LossSums::mean(sums.ag_crop),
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
/// when the batch had them (of a shard: its weighted shares).
struct MicroLosses {
    total: f64,
    ag: Option<f64>,
    cp: Option<f64>,
    ag_crop: Option<f64>,
}

impl MicroLosses {
    /// The sum of two shards' shares.
    fn plus(&self, o: &MicroLosses) -> MicroLosses {
        let add = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => Some(a + b),
            (a, b) => a.or(b),
        };
        MicroLosses {
            total: self.total + o.total,
            ag: add(self.ag, o.ag),
            cp: add(self.cp, o.cp),
            ag_crop: add(self.ag_crop, o.ag_crop),
        }
    }
}

/// The micro-batches' loss sums, in micro-batch order, with how many had `L_ag` and `L_cp`.
#[derive(Default)]
struct LossSums {
    total: f64,
    ag: (f64, usize),
    cp: (f64, usize),
    ag_crop: (f64, usize),
}

impl LossSums {
    fn add(&mut self, l: MicroLosses) {
        self.total += l.total;
        for (sum, term) in [
            (&mut self.ag, l.ag),
            (&mut self.cp, l.cp),
            (&mut self.ag_crop, l.ag_crop),
        ] {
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
/// parameters, the loss and its backward (over `opts.shards` row shards at once), the
/// gradients added to `acc`. A non-finite loss stops before the backward.
fn micro_batch(
    ctx: &MicroContext<'_>,
    batch: &Batch,
    pos: u64,
    rng: &mut impl Rng,
    acc: &mut Option<Grads>,
) -> Result<MicroLosses> {
    let shards = ctx.opts.shards.clamp(1, batch.len().max(1));
    let (g, losses) = if shards == 1 {
        forward_backward(ctx, batch, None, pos, rng)?
    } else {
        sharded(ctx, batch, shards, pos, rng)?
    };
    match acc.as_mut() {
        Some(a) => a.accumulate(&g)?,
        None => *acc = Some(g),
    }
    Ok(losses)
}

/// A shard's share of each term of the whole micro-batch's loss: `L_π0` is a mean over rows,
/// `L_ag` and `L_cp` means over the rows with a target and `L_ag^c` over the rows whose crop
/// holds a detail, so the micro-batch's loss is the sum over shards of
/// `pi0·L_π0 + target·(λ_ag·L_ag + λ_cp·L_cp) + detail·λ_ag^c·L_ag^c` of each shard.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ShardWeights {
    /// The shard's rows over the micro-batch's.
    pi0: f64,
    /// The shard's rows with a target over the micro-batch's (0 when it has none).
    target: f64,
    /// The shard's rows with a crop detail over the micro-batch's (0 when it has none).
    detail: f64,
}

/// Contiguous `(start, len)` row ranges of `rows` rows in `shards` parts, sizes differing by
/// at most one, the longer first.
fn shard_ranges(rows: usize, shards: usize) -> Vec<(usize, usize)> {
    let (q, r) = (rows / shards, rows % shards);
    let mut start = 0;
    (0..shards)
        .map(|i| {
            let len = q + usize::from(i < r);
            let range = (start, len);
            start += len;
            range
        })
        .filter(|&(_, len)| len > 0)
        .collect()
}

/// [`micro_batch`] over row shards in parallel. The noise and time are drawn for the whole
/// micro-batch first, in the order the unsharded loss draws them, so both see the same draws;
/// the shards' gradients and losses are summed in row order.
fn sharded(
    ctx: &MicroContext<'_>,
    batch: &Batch,
    shards: usize,
    pos: u64,
    rng: &mut impl Rng,
) -> Result<(Grads, MicroLosses)> {
    batch.validate(ctx.cfg)?;
    let mut whole = batch.clone();
    if whole.noise.is_none() {
        let a = &whole.actions;
        whole.noise = Some(sample_noise(rng, a.dims(), a.device())?);
    }
    if whole.time.is_none() {
        whole.time = Some(sample_time(rng, whole.len()));
    }
    let targets = whole.grounding.iter().filter(|t| t.is_some()).count();
    let details = |b: &Batch| {
        b.crop
            .as_ref()
            .map_or(0, |c| c.detail.iter().filter(|d| d.is_some()).count())
    };
    let share = |own: usize, all: usize| {
        if all == 0 {
            0.0
        } else {
            own as f64 / all as f64
        }
    };
    let all_details = details(&whole);
    let parts = shard_ranges(whole.len(), shards)
        .into_iter()
        .map(|(start, len)| {
            let part = whole.rows(start, len)?;
            let own = part.grounding.iter().filter(|t| t.is_some()).count();
            let w = ShardWeights {
                pi0: len as f64 / whole.len() as f64,
                target: share(own, targets),
                detail: share(details(&part), all_details),
            };
            Ok((part, w))
        })
        .collect::<Result<Vec<_>>>()?;
    let pools = shard_pools(parts.len())?;
    let run = |(part, w): &(Batch, ShardWeights), pool: &rayon::ThreadPool| {
        pool.install(|| {
            // Noise and time are in the part: the loss draws nothing from this generator.
            let mut unused = rand::rngs::StdRng::seed_from_u64(0);
            forward_backward(ctx, part, Some(*w), pos, &mut unused)
        })
    };
    let done: Vec<Result<(Grads, MicroLosses)>> = std::thread::scope(|s| {
        let others: Vec<_> = parts[1..]
            .iter()
            .zip(&pools[1..])
            .map(|(p, pool)| s.spawn(move || run(p, pool)))
            .collect();
        let mut done = vec![run(&parts[0], &pools[0])];
        for h in others {
            done.push(
                h.join()
                    .unwrap_or_else(|_| Err(Error::internal("a shard's thread panicked"))),
            );
        }
        done
    });
    let mut total: Option<(Grads, MicroLosses)> = None;
    for r in done {
        let (g, l) = r?;
        total = Some(match total {
            None => (g, l),
            Some((mut acc, sum)) => {
                acc.accumulate(&g)?;
                (acc, sum.plus(&l))
            }
        });
    }
    total.ok_or_else(|| Error::internal("a micro-batch without rows"))
}

/// One thread pool per shard, splitting the current pool's threads between them (at least one
/// each), kept for the process: shards on one shared pool steal each other's fine-grained
/// tasks and ran slower than one shard at a time.
fn shard_pools(shards: usize) -> Result<std::sync::Arc<Vec<rayon::ThreadPool>>> {
    use std::sync::{Arc, Mutex, OnceLock};
    type Pools = Option<(usize, Arc<Vec<rayon::ThreadPool>>)>;
    static POOLS: OnceLock<Mutex<Pools>> = OnceLock::new();
    let threads = (rayon::current_num_threads() / shards).max(1);
    let mut held = POOLS
        .get_or_init(|| Mutex::new(None))
        .lock()
        .map_err(|_| Error::internal("shard pools poisoned"))?;
    if let Some((n, p)) = held.as_ref().filter(|(n, _)| *n == shards) {
        debug_assert_eq!(*n, p.len());
        return Ok(p.clone());
    }
    let pools = (0..shards)
        .map(|i| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(move |t| format!("shard-{i}-{t}"))
                .build()
                .map_err(|e| Error::internal(format!("shard thread pool: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let pools = Arc::new(pools);
    *held = Some((shards, pools.clone()));
    Ok(pools)
}

/// The loss of `batch` (weighted by `w` when it is a shard), its backward and the gradients
/// of the optimiser's groups. A non-finite loss stops before the backward.
fn forward_backward(
    ctx: &MicroContext<'_>,
    batch: &Batch,
    w: Option<ShardWeights>,
    pos: u64,
    rng: &mut impl Rng,
) -> Result<(Grads, MicroLosses)> {
    let (opt, opts, step) = (ctx.opt, ctx.opts, ctx.step);
    let mut model = ctx.params.model(ctx.cfg, opts.dtype, ctx.device)?;
    let remat = opts.recompute.then(|| recomputation(opt));
    model.recompute = remat.clone();
    let terms = training_loss(&model, batch, &opts.objectives, rng)?;
    let (loss, losses) = weighted(&terms, w, &opts.objectives)?;
    if !losses.total.is_finite() {
        return Err(Error::input(format!(
            "non-finite loss {} at step {step}, batch at data position {pos}; \
             parameters left unchanged",
            losses.total
        )));
    }
    let mut store = loss.backward()?;
    if let Some(r) = &remat {
        r.sink.drain_into(&mut store)?;
    }
    Ok((Grads::from_store(&opt.groups, &store), losses))
}

/// What the backward runs on and the losses to report: the loss terms as they are, or a
/// shard's weighted share of them (`w`).
fn weighted(
    terms: &LossTerms,
    w: Option<ShardWeights>,
    obj: &Objectives,
) -> Result<(Tensor, MicroLosses)> {
    let value = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
    let ag = terms.ag.as_ref().map(value).transpose()?;
    let cp = terms.cp.as_ref().map(value).transpose()?;
    let ag_crop = terms.ag_crop.as_ref().map(value).transpose()?;
    let Some(w) = w else {
        let total = value(&terms.total)?;
        return Ok((
            terms.total.clone(),
            MicroLosses {
                total,
                ag,
                cp,
                ag_crop,
            },
        ));
    };
    let dtype = terms.pi0.dtype();
    let mut loss = (&terms.pi0 * w.pi0)?;
    for (term, lambda, share) in [
        (&terms.ag, obj.lambda_ag, w.target),
        (&terms.cp, obj.lambda_cp, w.target),
        (&terms.ag_crop, obj.lambda_ag_crop, w.detail),
    ] {
        if let Some(t) = term {
            loss = (loss + (t.to_dtype(dtype)? * (lambda * share))?)?;
        }
    }
    let total = value(&loss)?;
    let share = |v: Option<f64>, w: f64| v.map(|v| v * w);
    Ok((
        loss,
        MicroLosses {
            total,
            ag: share(ag, w.target),
            cp: share(cp, w.target),
            ag_crop: share(ag_crop, w.detail),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::shard_ranges;

    #[test]
    fn shard_ranges_cover_the_rows_in_order() {
        assert_eq!(shard_ranges(8, 2), vec![(0, 4), (4, 4)]);
        assert_eq!(shard_ranges(5, 3), vec![(0, 2), (2, 2), (4, 1)]);
        assert_eq!(shard_ranges(2, 3), vec![(0, 1), (1, 1)]);
        for rows in 1..12 {
            for shards in 1..6 {
                let r = shard_ranges(rows, shards);
                let (mut next, lens): (usize, Vec<usize>) = (0, r.iter().map(|x| x.1).collect());
                for &(start, len) in &r {
                    assert_eq!(start, next);
                    assert!(len > 0);
                    next += len;
                }
                assert_eq!(next, rows);
                assert!(lens.iter().max().unwrap() - lens.iter().min().unwrap() <= 1);
            }
        }
    }
}
