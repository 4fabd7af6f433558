//! The trainable state over a frozen base: f32 `Var`s for the fully trained keys, LoRA factors
//! for the adapted projections, and every other tensor kept as loaded (the checkpoint's
//! dtype), never a `Var`, so it gets no gradient.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use crate::optim::ParamGroup;
use crate::select::{group_of, lora_keys, Group, TrainableSpec};
use atvla::error::{Error, Result};
use atvla::model::checkpoint::{Make, TensorSource, ToWrite, Weights};
use atvla::model::pi0::Pi0Model;
use atvla::nn::Lora;
use atvla::Pi0Config;

/// One adapter's trainable factors: `A: [r, in]`, `B: [out, r]`.
#[derive(Debug, Clone)]
pub struct LoraVars {
    pub a: Var,
    pub b: Var,
    pub scale: f64,
}

impl LoraVars {
    pub fn lora(&self) -> Lora {
        Lora {
            a: self.a.as_tensor().clone(),
            b: self.b.as_tensor().clone(),
            scale: self.scale,
        }
    }
}

/// The model's parameters for one fine-tune.
#[derive(Debug)]
pub struct TrainableParams {
    /// Every checkpoint key; a fully trained key maps to its `Var`'s tensor.
    pub tensors: BTreeMap<String, Tensor>,
    /// Adapters by the weight key they adapt (`….weight`).
    pub adapters: BTreeMap<String, LoraVars>,
    /// The optimiser's groups: one per [`Group`] present, then `lora`.
    pub groups: Vec<ParamGroup>,
}

impl TrainableParams {
    /// Marks the keys `spec` selects as f32 `Var`s and adds adapters. LoRA factors start as
    /// PEFT's (`peft/tuners/lora/layer.py` `reset_lora_parameters`): `A ~ U(±1/√in)`
    /// (Kaiming-uniform with `a = √5`), `B = 0`, so step 0 reproduces the base model.
    pub fn new(
        base: BTreeMap<String, Tensor>,
        cfg: &Pi0Config,
        spec: &TrainableSpec,
        weight_decay: f64,
        seed: u64,
    ) -> Result<Self> {
        let mut tensors = base;
        let mut by_group: Vec<(Group, Vec<(String, Var)>)> = Vec::new();
        for (key, t) in tensors.iter_mut() {
            let Some(g) = group_of(spec, cfg, key) else {
                continue;
            };
            let v = Var::from_tensor(&t.to_dtype(DType::F32)?)?;
            *t = v.as_tensor().clone();
            match by_group.iter_mut().find(|(h, _)| *h == g) {
                Some((_, list)) => list.push((key.clone(), v)),
                None => by_group.push((g, vec![(key.clone(), v)])),
            }
        }
        let mut groups: Vec<ParamGroup> = by_group
            .into_iter()
            .map(|(g, params)| ParamGroup {
                name: g.name().to_string(),
                params,
                lr_scale: 1.0,
                weight_decay,
            })
            .collect();
        let mut adapters = BTreeMap::new();
        if let Some(ls) = &spec.lora {
            if ls.rank == 0 {
                return Err(Error::config("LoRA rank must be at least 1"));
            }
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let keys: Vec<String> = lora_keys(spec, tensors.keys().map(String::as_str))
                .into_iter()
                .map(|(k, _)| k.to_string())
                .collect();
            let mut lora_params = Vec::new();
            for key in keys {
                let w = &tensors[&key];
                let (out, inp) = w.dims2()?;
                let bound = 1.0 / (inp as f64).sqrt();
                let a: Vec<f32> = (0..ls.rank * inp)
                    .map(|_| rng.random_range(-bound..bound) as f32)
                    .collect();
                let dev = w.device();
                let a = Var::from_tensor(&Tensor::from_vec(a, (ls.rank, inp), dev)?)?;
                let b = Var::zeros((out, ls.rank), DType::F32, dev)?;
                lora_params.push((format!("{key}.lora_A"), a.clone()));
                lora_params.push((format!("{key}.lora_B"), b.clone()));
                adapters.insert(
                    key,
                    LoraVars {
                        a,
                        b,
                        scale: ls.scale(),
                    },
                );
            }
            groups.push(ParamGroup {
                name: "lora".into(),
                params: lora_params,
                lr_scale: 1.0,
                weight_decay,
            });
        }
        Ok(Self {
            tensors,
            adapters,
            groups,
        })
    }

    /// The model over the current values. Build it again after each update: layers hold the
    /// tensors they were built from, and a frozen weight converted to `dtype` is a copy.
    pub fn model(&self, cfg: &Pi0Config, dtype: DType, device: &Device) -> Result<Pi0Model> {
        Pi0Model::load_unstacked(self, cfg, dtype, device)
    }

    /// The keys trained in full (f32 `Var`s).
    fn fully_trained(&self) -> std::collections::BTreeSet<&str> {
        self.groups
            .iter()
            .filter(|g| g.name != "lora")
            .flat_map(|g| g.params.iter().map(|(k, _)| k.as_str()))
            .collect()
    }

    /// The export, as `checkpoint::save_plan` writes it one tensor at a time: every adapter
    /// folded into its weight (`W + (α/r)·B·A` in f32), fully trained keys at their f32
    /// values, frozen tensors as `stored` (the run's starting checkpoint) holds them: a tensor
    /// an earlier phase trained and wrote in f32 goes back unrounded although this phase ran
    /// it in a bf16 base, and the `W` of an adapter over a frozen weight is the stored one,
    /// not its bf16 copy (over a fully trained weight, the trained `W`). So nothing is rounded
    /// at a hand-off; `round_to` writes every tensor in that dtype instead (the old
    /// single-dtype export). Keys `stored` lacks (modules this run added) are written as held.
    /// Reads and merges run on the CPU: the writer needs host memory anyway.
    pub fn export_plan<'a>(
        &'a self,
        stored: Option<&'a Weights>,
        round_to: Option<DType>,
    ) -> Vec<ToWrite<'a>> {
        let full = self.fully_trained();
        let cpu = &Device::Cpu;
        self.tensors
            .iter()
            .map(|(k, t)| {
                let trained = full.contains(k.as_str());
                // The stored tensor, if this run did not train it in full.
                let src = stored
                    .filter(|_| !trained)
                    .and_then(|w| Some((w, w.dtype(k)?)));
                let value = move |dt: DType| -> Result<Tensor> {
                    match src {
                        Some((w, _)) => w.tensor(k, t.dims(), dt, cpu),
                        None => Ok(t.detach().to_device(cpu)?.to_dtype(dt)?),
                    }
                };
                let (dtype, make): (DType, Box<dyn Fn() -> Result<Tensor> + 'a>) =
                    match self.adapters.get(k) {
                        Some(l) => (
                            DType::F32,
                            Box::new(move || {
                                let delta = l.lora().delta()?.to_device(cpu)?;
                                Ok((value(DType::F32)? + delta)?)
                            }),
                        ),
                        None => {
                            let dt = match src {
                                Some((_, stored_dt)) => stored_dt,
                                None if trained => DType::F32,
                                None => t.dtype(),
                            };
                            (dt, Box::new(move || value(dt)))
                        }
                    };
                ToWrite {
                    name: k.clone(),
                    dtype: round_to.unwrap_or(dtype),
                    shape: t.dims().to_vec(),
                    make: Make::Tensor(make),
                }
            })
            .collect()
    }

    /// A plain checkpoint in memory: every adapter folded into its weight (`W + (α/r)·B·A`, in
    /// the weight's dtype), fully trained keys at their trained values. (An export writes
    /// [`Self::export_plan`], which rounds nothing.)
    pub fn merged(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (k, t) in &self.tensors {
            let t = match self.adapters.get(k) {
                Some(l) => {
                    let dt = t.dtype();
                    (t.to_dtype(DType::F32)? + l.lora().delta()?)?.to_dtype(dt)?
                }
                None => t.clone(),
            };
            out.insert(k.clone(), t.detach());
        }
        Ok(out)
    }
}

impl TensorSource for TrainableParams {
    fn tensor(
        &self,
        canonical: &str,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        self.tensors.tensor(canonical, shape, dtype, device)
    }

    fn lora(&self, canonical_weight: &str) -> Result<Option<Lora>> {
        Ok(self.adapters.get(canonical_weight).map(LoraVars::lora))
    }
}
