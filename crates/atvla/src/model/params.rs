//! Parameter paths, each written once where a layer reads it (as candle's
//! `VarBuilder::pp` in `candle-nn/src/var_builder.rs`).
//!
//! A [`Params`] is a path prefix over a [`TensorSource`]: loading from a checkpoint, from an
//! in-memory map (random init, training state) and the shape-only walk that lists every key the
//! model reads ([`ShapeWalk`]: random init, the unknown-key check) all run the same layer
//! constructors, so the key names live in those constructors only.

use std::cell::RefCell;

use candle_core::{DType, Device, Tensor};

use crate::error::Result;
use crate::model::checkpoint::TensorSource;
use crate::nn::Linear;

/// A path prefix over a tensor source, on one device.
#[derive(Clone)]
pub struct Params<'a> {
    src: &'a dyn TensorSource,
    prefix: String,
    device: Device,
}

impl<'a> Params<'a> {
    pub fn new(src: &'a dyn TensorSource, device: &Device) -> Self {
        Self {
            src,
            prefix: String::new(),
            device: device.clone(),
        }
    }

    /// The sub-tree `segment` (may itself be dotted, e.g. `"vision_tower.vision_model"`).
    pub fn pp(&self, segment: impl std::fmt::Display) -> Self {
        Self {
            src: self.src,
            prefix: self.name(&segment.to_string()),
            device: self.device.clone(),
        }
    }

    /// The full key of `leaf` under this prefix.
    pub fn name(&self, leaf: &str) -> String {
        if self.prefix.is_empty() {
            leaf.to_string()
        } else {
            format!("{}.{leaf}", self.prefix)
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The tensor `leaf` with exactly `shape`, in `dtype` on this device.
    pub fn get(&self, leaf: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        self.src
            .tensor(&self.name(leaf), shape, dtype, &self.device)
    }

    /// `weight: [out, inp]` and `bias: [out]` of an affine layer.
    pub fn linear(&self, out: usize, inp: usize, dtype: DType) -> Result<Linear> {
        let mut l = Linear::new(
            self.get("weight", &[out, inp], dtype)?,
            Some(self.get("bias", &[out], dtype)?),
        );
        l.lora = self.src.lora(&self.name("weight"))?;
        Ok(l)
    }

    /// `weight: [out, inp]` of a bias-free layer (Gemma's projections).
    pub fn linear_no_bias(&self, out: usize, inp: usize, dtype: DType) -> Result<Linear> {
        let mut l = Linear::new(self.get("weight", &[out, inp], dtype)?, None);
        l.lora = self.src.lora(&self.name("weight"))?;
        Ok(l)
    }
}

/// A source that records every key and shape asked for, in order, and hands out zero-cost
/// placeholders (a broadcast scalar: no storage of the full shape is allocated), so walking the
/// real-size model costs almost nothing.
#[derive(Default)]
pub struct ShapeWalk {
    seen: RefCell<Vec<(String, Vec<usize>)>>,
}

impl ShapeWalk {
    /// Every key read, with its shape, in the order the layers read them.
    pub fn into_shapes(self) -> Vec<(String, Vec<usize>)> {
        self.seen.into_inner()
    }
}

impl TensorSource for ShapeWalk {
    fn tensor(
        &self,
        canonical: &str,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        self.seen
            .borrow_mut()
            .push((canonical.to_string(), shape.to_vec()));
        Ok(Tensor::zeros((), dtype, device)?.broadcast_as(shape)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_nest_and_the_walk_records_them_in_order() -> Result<()> {
        let walk = ShapeWalk::default();
        let root = Params::new(&walk, &Device::Cpu);
        let l = root.pp("model.layers").pp(3);
        l.pp("q_proj").linear(4, 2, DType::F32)?;
        root.get("norm", &[4], DType::F32)?;
        assert_eq!(
            walk.into_shapes(),
            vec![
                ("model.layers.3.q_proj.weight".to_string(), vec![4, 2]),
                ("model.layers.3.q_proj.bias".to_string(), vec![4]),
                ("norm".to_string(), vec![4]),
            ]
        );
        Ok(())
    }
}
