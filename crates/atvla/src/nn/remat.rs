//! Recomputation ("gradient checkpointing", openpi's `nn.remat`): a block's forward runs
//! without a graph, so none of its intermediates outlive it; its backward recomputes the
//! block from the saved input and backpropagates the incoming gradient through the
//! recomputed graph.
//!
//! candle's backward only passes gradients to an op's (at most three) tensor arguments, so the
//! block's parameter gradients leave through a [`GradSink`] instead, which the trainer adds to
//! the `GradStore`'s.

use std::sync::{Arc, Mutex};

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor, Var};

use crate::error::{Error, Result};

/// A block `x ↦ y` to recompute: the same closure runs in the forward and in the backward.
pub type Block = Arc<dyn Fn(&Tensor) -> candle_core::Result<Tensor> + Send + Sync>;

/// Parameter gradients gathered by recomputed blocks, summed per `Var`.
#[derive(Clone, Default)]
pub struct GradSink {
    inner: Arc<Mutex<Vec<(Var, Tensor)>>>,
}

impl GradSink {
    fn add(&self, var: &Var, g: &Tensor) -> candle_core::Result<()> {
        let mut v = self
            .inner
            .lock()
            .map_err(|_| candle_core::Error::Msg("remat: gradient sink poisoned".into()))?;
        match v
            .iter_mut()
            .find(|(w, _)| w.as_tensor().id() == var.as_tensor().id())
        {
            Some((_, acc)) => *acc = (&*acc + g)?,
            None => v.push((var.clone(), g.clone())),
        }
        Ok(())
    }

    /// How many parameters have gathered gradients.
    pub fn len(&self) -> usize {
        self.inner.lock().map(|v| v.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds the gathered gradients into `store` and empties the sink.
    pub fn drain_into(&self, store: &mut GradStore) -> Result<()> {
        let mut v = self
            .inner
            .lock()
            .map_err(|_| Error::internal("remat: gradient sink poisoned"))?;
        for (var, g) in v.drain(..) {
            let sum = match store.get(var.as_tensor()) {
                Some(prev) => (prev + &g)?,
                None => g,
            };
            store.insert(var.as_tensor(), sum);
        }
        Ok(())
    }
}

/// What a recomputed forward needs: every trainable `Var` (a block reports the gradients of
/// those it reads) and the sink their gradients go to.
#[derive(Clone, Default)]
pub struct Recomputation {
    pub vars: Vec<Var>,
    pub sink: GradSink,
}

impl Recomputation {
    /// [`checkpoint`] with these vars and this sink.
    pub fn checkpoint(&self, block: Block, x: &Tensor) -> Result<Tensor> {
        checkpoint(block, self.vars.clone(), &self.sink, x)
    }
}

/// The identity on its second argument (the block's output, computed without a graph), whose
/// backward recomputes the block from the first (its input). The third argument is one of the
/// block's parameters: it only makes candle track the node when the input is frozen.
struct Recompute {
    block: Block,
    params: Vec<Var>,
    sink: GradSink,
}

impl CustomOp3 for Recompute {
    fn name(&self) -> &'static str {
        "remat"
    }

    fn cpu_fwd(
        &self,
        _xs: &CpuStorage,
        _xl: &Layout,
        ys: &CpuStorage,
        yl: &Layout,
        _anchor: &CpuStorage,
        _al: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (o, e) = yl
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("remat: output not contiguous".into()))?;
        let out = match ys {
            CpuStorage::F32(v) => CpuStorage::F32(v[o..e].to_vec()),
            CpuStorage::F64(v) => CpuStorage::F64(v[o..e].to_vec()),
            CpuStorage::BF16(v) => CpuStorage::BF16(v[o..e].to_vec()),
            CpuStorage::F16(v) => CpuStorage::F16(v[o..e].to_vec()),
            _ => return Err(candle_core::Error::Msg("remat: float outputs only".into())),
        };
        Ok((out, yl.shape().clone()))
    }

    /// The same identity on the GPU: [`checkpoint`] hands over a fresh contiguous output (from
    /// offset 0, the whole buffer), which candle's CUDA clone copies as a whole. Without the
    /// `cuda` feature these are candle's placeholder types, never reached.
    fn cuda_fwd(
        &self,
        _xs: &candle_core::CudaStorage,
        _xl: &Layout,
        ys: &candle_core::CudaStorage,
        yl: &Layout,
        _anchor: &candle_core::CudaStorage,
        _al: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use candle_core::backend::BackendStorage;
        if !yl.is_contiguous() || yl.start_offset() != 0 {
            return Err(candle_core::Error::Msg(
                "remat: the block's output must be a fresh contiguous tensor".into(),
            ));
        }
        Ok((ys.try_clone(yl)?, yl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _y: &Tensor,
        _anchor: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let xv = Var::from_tensor(&x.detach())?;
        let y = (self.block)(xv.as_tensor())?;
        // d⟨y, g⟩/dθ = gᵀ·∂y/∂θ: one backward through the recomputed block.
        let g = (y * grad.detach())?.sum_all()?.backward()?;
        // Detached: candle's gradients are built from the graph's tensors and would keep the
        // whole recomputed layer alive through their op history.
        for p in &self.params {
            if let Some(gp) = g.get(p.as_tensor()) {
                self.sink.add(p, &gp.detach())?;
            }
        }
        let gx = if x.track_op() {
            g.get(xv.as_tensor()).map(Tensor::detach)
        } else {
            None
        };
        Ok((gx, None, None))
    }
}

/// `block(x)` with recomputation: the forward keeps only `x` and the output; the backward
/// reruns `block`, passes `dL/dx` on to the graph before it, and puts the gradients of
/// `params` (every `Var` the block reads) into `sink`. On the CPU and CUDA (the op's forward is
/// a copy; its backward is candle ops); on other devices the block runs with its graph kept
/// (no recomputation, logged once), which gives the same gradients with more memory.
pub fn checkpoint(block: Block, params: Vec<Var>, sink: &GradSink, x: &Tensor) -> Result<Tensor> {
    let dev = x.device();
    if !(dev.is_cpu() || dev.is_cuda()) {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            tracing::warn!(
                "remat: no recomputation on {dev:?} (CPU and CUDA only): blocks keep their graphs"
            );
        });
        return Ok(block(x)?);
    }
    // Detached: the block's graph (all its intermediates) is dropped here. Off the CPU the op
    // copies the output's whole buffer: make it a fresh one.
    let y = block(&x.detach())?.detach();
    let y = if dev.is_cpu() {
        y.contiguous()?
    } else {
        y.affine(1.0, 0.0)?
    };
    let anchor = match params.first() {
        Some(p) => p.as_tensor().clone(),
        None if x.track_op() => x.clone(),
        None => return Ok(y),
    };
    let op = Recompute {
        block,
        params,
        sink: sink.clone(),
    };
    Ok(x.apply_op3(&y, &anchor, op)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck::{det_tensor, var};
    use crate::nn::Linear;

    /// Two tanh-MLP blocks with their own weights, then a scalar loss.
    fn blocks(seed: u64) -> candle_core::Result<(Vec<Block>, Vec<Vec<Var>>)> {
        let mut bs: Vec<Block> = Vec::new();
        let mut ps = Vec::new();
        for i in 0..2 {
            let w1 = var(&[12, 8], seed + 10 * i)?;
            let w2 = var(&[8, 12], seed + 10 * i + 1)?;
            let b1 = var(&[12], seed + 10 * i + 2)?;
            let (l1, l2) = (
                Linear::new(w1.as_tensor().clone(), Some(b1.as_tensor().clone())),
                Linear::new(w2.as_tensor().clone(), None),
            );
            bs.push(Arc::new(move |x: &Tensor| {
                let h = l1.forward(x)?.tanh()?;
                x + l2.forward(&h)?
            }));
            ps.push(vec![w1, w2, b1]);
        }
        Ok((bs, ps))
    }

    #[test]
    fn recomputation_gives_the_plain_graphs_gradients() -> Result<()> {
        let (bs, ps) = blocks(3)?;
        let x0 = var(&[5, 8], 1)?;
        let target = det_tensor(&[5, 8], 2)?;
        let loss = |y: &Tensor| -> candle_core::Result<Tensor> { (y - &target)?.sqr()?.sum_all() };

        let mut y = x0.as_tensor().clone();
        for b in &bs {
            y = b(&y)?;
        }
        let plain = loss(&y)?.backward()?;

        let sink = GradSink::default();
        let mut y = x0.as_tensor().clone();
        for (b, p) in bs.iter().zip(&ps) {
            y = checkpoint(b.clone(), p.clone(), &sink, &y)?;
        }
        let mut re = loss(&y)?.backward()?;
        sink.drain_into(&mut re)?;

        let all: Vec<&Var> = ps.iter().flatten().chain(std::iter::once(&x0)).collect();
        for v in all {
            let a = plain.get(v.as_tensor()).expect("plain gradient");
            let b = re.get(v.as_tensor()).expect("recomputed gradient");
            // Without op history: a gradient that tracked ops would keep the recomputed
            // block's whole graph alive (the memory recomputation exists to free).
            assert!(!b.track_op());
            let num = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?;
            let den = a.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?;
            assert!(num <= 1e-12 * den.max(1.0), "rel {}", num / den);
        }
        Ok(())
    }
}
