//! Checkpoints: `model.safetensors` in LeRobot's or openpi's PyTorch key layout, memory-mapped.
//!
//! Inside the crate every tensor has its *canonical* name, openpi's PyTorch name
//! (`paligemma_with_expert.paligemma.model.…`, `state_proj.weight`, …). LeRobot prefixes every key
//! with `model.`. All renaming lives in [`canonical_name`]; on disk the published names are kept.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::pi0;
use crate::model::prefix::EMBED_TOKENS;

mod write;
pub use write::{save, save_plan, Make, ToWrite};

/// PaliGemma's `lm_head`, tied to the token embedder; released files keep only this name
/// (safetensors' `save_model` drops the duplicate), LeRobot's state dict has both.
pub const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";

/// The action expert's `lm_head`: in LeRobot's and openpi's state dicts, unused by π0.
pub const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";

/// The token embedder's key, the tensor `LM_HEAD` is tied to.
fn embed_key() -> String {
    format!("{}.{}.weight", pi0::PALIGEMMA, EMBED_TOKENS)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointLayout {
    /// `model.paligemma_with_expert.…` (LeRobot `PI0Policy.save_pretrained`).
    LeRobot,
    /// `paligemma_with_expert.…` (openpi's PyTorch port).
    OpenPi,
}

impl CheckpointLayout {
    pub fn disk_name(self, canonical: &str) -> String {
        match self {
            CheckpointLayout::LeRobot => format!("model.{canonical}"),
            CheckpointLayout::OpenPi => canonical.to_string(),
        }
    }
}

/// Maps a key found on disk to its canonical name (or `None` for tensors we never use).
pub fn canonical_name(key: &str) -> Option<String> {
    let k = key.strip_prefix("model.").unwrap_or(key);
    // The expert's lm_head is in LeRobot's state dict but unused by π0.
    if k.starts_with("paligemma_with_expert.gemma_expert.lm_head") {
        return None;
    }
    let mut k = k.to_string();
    // Old `lerobot/pi0` layout (transformers 4 PaliGemma nesting).
    for (old, new) in [
        (
            "paligemma_with_expert.paligemma.language_model.lm_head",
            "paligemma_with_expert.paligemma.lm_head",
        ),
        (
            "paligemma_with_expert.paligemma.language_model.model.",
            "paligemma_with_expert.paligemma.model.language_model.",
        ),
        (
            "paligemma_with_expert.paligemma.vision_tower.",
            "paligemma_with_expert.paligemma.model.vision_tower.",
        ),
        (
            "paligemma_with_expert.paligemma.multi_modal_projector.",
            "paligemma_with_expert.paligemma.model.multi_modal_projector.",
        ),
    ] {
        if let Some(rest) = k.strip_prefix(old) {
            k = format!("{new}{rest}");
        }
    }
    // Some pi0 files name the action–time MLP `time_mlp_*` (LeRobot renames it the same way).
    for (old, new) in [
        ("time_mlp_in.", "action_time_mlp_in."),
        ("time_mlp_out.", "action_time_mlp_out."),
    ] {
        if let Some(rest) = k.strip_prefix(old) {
            k = format!("{new}{rest}");
        }
    }
    Some(k)
}

/// Where model tensors come from: a file, or an in-memory map (random init, training state).
pub trait TensorSource {
    /// The tensor `canonical` with exactly `shape`, converted to `dtype` on `device`.
    fn tensor(
        &self,
        canonical: &str,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor>;

    /// The LoRA adapter of the affine layer whose weight is `canonical_weight`, if the source
    /// carries one (training); checkpoints carry none.
    fn lora(&self, _canonical_weight: &str) -> Result<Option<crate::nn::Lora>> {
        Ok(None)
    }
}

/// A memory-mapped `model.safetensors`.
///
/// Each tensor is copied out of the map once, converted to the requested dtype, and its pages
/// are then released (`MADV_DONTNEED` on the read-only map), so loading a 13 GB f32 checkpoint
/// peaks near the model's own size rather than twice it.
pub struct Weights {
    path: PathBuf,
    mmap: memmap2::Mmap,
    layout: CheckpointLayout,
    /// canonical name → key on disk
    keys: HashMap<String, String>,
    /// key on disk → (dtype, shape, byte range in the file)
    infos: HashMap<String, (safetensors::Dtype, Vec<usize>, std::ops::Range<usize>)>,
    /// The base dtype an export recorded (`__metadata__`, [`BASE_DTYPE_KEY`]).
    recorded_base: Option<DType>,
}

/// The `__metadata__` key under which an export records the dtype its frozen base ran in.
pub const BASE_DTYPE_KEY: &str = "atvla.base_dtype";

fn dtype_name(dtype: DType) -> Option<&'static str> {
    Some(match dtype {
        DType::F32 => "F32",
        DType::BF16 => "BF16",
        DType::F16 => "F16",
        DType::F64 => "F64",
        _ => return None,
    })
}

fn dtype_named(name: &str) -> Option<DType> {
    [DType::F32, DType::BF16, DType::F16, DType::F64]
        .into_iter()
        .find(|d| dtype_name(*d) == Some(name))
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("path", &self.path)
            .field("tensors", &self.infos.len())
            .finish()
    }
}

impl Weights {
    pub fn open(path: &Path) -> Result<Self> {
        let pstr = path.display().to_string();
        let file = std::fs::File::open(path).map_err(|e| Error::Checkpoint {
            path: pstr.clone(),
            msg: if e.kind() == std::io::ErrorKind::NotFound {
                "file does not exist".into()
            } else {
                format!("cannot open: {e}")
            },
        })?;
        // SAFETY: the file is mapped read-only and never written through this map; safetensors
        // validates the header and every tensor's byte range against the file size below.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::Checkpoint {
            path: pstr.clone(),
            msg: format!("cannot map: {e}"),
        })?;
        let st = safetensors::SafeTensors::deserialize(&mmap).map_err(|e| Error::Checkpoint {
            path: pstr.clone(),
            msg: format!("not a valid safetensors file: {e}"),
        })?;
        let recorded_base = safetensors::SafeTensors::read_metadata(&mmap)
            .ok()
            .and_then(|(_, m)| m.metadata().as_ref()?.get(BASE_DTYPE_KEY).cloned())
            .and_then(|n| dtype_named(&n));
        let base = mmap.as_ptr() as usize;
        let mut infos = HashMap::new();
        for (name, view) in st.tensors() {
            let start = view.data().as_ptr() as usize - base;
            let range = start..start + view.data().len();
            infos.insert(name, (view.dtype(), view.shape().to_vec(), range));
        }
        drop(st);
        let names: Vec<String> = infos.keys().cloned().collect();
        let layout = if names
            .iter()
            .any(|n| n.starts_with("model.paligemma_with_expert."))
        {
            CheckpointLayout::LeRobot
        } else if names
            .iter()
            .any(|n| n.starts_with("paligemma_with_expert."))
        {
            CheckpointLayout::OpenPi
        } else {
            return Err(Error::Checkpoint {
                path: pstr,
                msg: "no `paligemma_with_expert.*` tensors: not a π0 checkpoint in LeRobot or \
                      openpi PyTorch layout"
                    .into(),
            });
        };
        let mut keys = HashMap::new();
        for n in names {
            if let Some(c) = canonical_name(&n) {
                keys.insert(c, n);
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            mmap,
            layout,
            keys,
            infos,
            recorded_base,
        })
    }

    pub fn layout(&self) -> CheckpointLayout {
        self.layout
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn contains(&self, canonical: &str) -> bool {
        self.resolve(canonical).is_some()
    }

    /// Keys on disk outside `known` (canonical names; see `model::pi0::param_shapes`), e.g. a
    /// typo'd or foreign key. The tied `lm_head` is known whenever the embedder is.
    pub fn unknown_keys<'k>(&self, known: impl IntoIterator<Item = &'k str>) -> Vec<String> {
        let known: std::collections::HashSet<&str> = known.into_iter().collect();
        let mut out: Vec<String> = self
            .keys
            .iter()
            .filter(|(c, _)| !known.contains(c.as_str()) && c.as_str() != LM_HEAD)
            .map(|(_, disk)| disk.clone())
            .collect();
        out.sort();
        out
    }

    /// Shape of a tensor on disk, by canonical name.
    pub fn shape(&self, canonical: &str) -> Option<Vec<usize>> {
        let key = self.resolve(canonical)?;
        self.infos.get(key).map(|(_, s, _)| s.clone())
    }

    /// dtype of a tensor on disk, by canonical name (`None` if absent or not a float type).
    pub fn dtype(&self, canonical: &str) -> Option<DType> {
        let key = self.resolve(canonical)?;
        match self.infos.get(key)?.0 {
            safetensors::Dtype::F32 => Some(DType::F32),
            safetensors::Dtype::BF16 => Some(DType::BF16),
            safetensors::Dtype::F16 => Some(DType::F16),
            safetensors::Dtype::F64 => Some(DType::F64),
            _ => None,
        }
    }

    /// The frozen base's dtype: the one an export recorded, else the narrowest float dtype
    /// stored (bf16 before f16 on a tie). A fine-tune's export keeps the tensors it trained in
    /// f32 beside a bf16 base, so the first key's dtype would not do, and after a phase that
    /// trained every tensor only the record says the base was bf16.
    pub fn base_dtype(&self) -> Option<DType> {
        self.recorded_base.or_else(|| {
            self.keys
                .keys()
                .filter_map(|k| self.dtype(k))
                .min_by_key(|d| (d.size_in_bytes(), *d != DType::BF16))
        })
    }

    fn resolve(&self, canonical: &str) -> Option<&String> {
        self.keys.get(canonical).or_else(|| {
            // Tied embeddings: released files keep only `lm_head.weight`.
            if canonical == embed_key() {
                self.keys.get(LM_HEAD)
            } else {
                None
            }
        })
    }

    /// Drops the map's pages of `range` from memory (they are re-read from the file if needed).
    fn release(&self, range: &std::ops::Range<usize>) {
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        let page = if page > 0 { page as usize } else { 4096 };
        let start = range.start.div_ceil(page) * page;
        let end = range.end / page * page;
        if end > start {
            // SAFETY: MADV_DONTNEED on a read-only, file-backed shared map only discards cached
            // pages; later reads fault them back in from the file. No slice into it is alive here.
            let _ = unsafe {
                self.mmap.unchecked_advise_range(
                    memmap2::UncheckedAdvice::DontNeed,
                    start,
                    end - start,
                )
            };
        }
    }
}

/// The error every source gives for a tensor of the wrong shape.
fn check_shape(path: &str, name: &str, got: &[usize], expected: &[usize]) -> Result<()> {
    if got != expected {
        return Err(Error::ShapeMismatch {
            path: path.to_string(),
            name: name.to_string(),
            expected: expected.to_vec(),
            got: got.to_vec(),
        });
    }
    Ok(())
}

impl TensorSource for Weights {
    fn tensor(
        &self,
        canonical: &str,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        use candle_core::safetensors::Load;
        let path = self.path.display().to_string();
        let key = self
            .resolve(canonical)
            .ok_or_else(|| Error::MissingTensor {
                path: path.clone(),
                name: self.layout.disk_name(canonical),
            })?;
        let (st_dtype, st_shape, range) =
            self.infos.get(key).ok_or_else(|| Error::MissingTensor {
                path: path.clone(),
                name: key.clone(),
            })?;
        check_shape(&path, key, st_shape, shape)?;
        let view = safetensors::tensor::TensorView::new(
            *st_dtype,
            st_shape.clone(),
            &self.mmap[range.clone()],
        )
        .map_err(|e| Error::Checkpoint {
            path: path.clone(),
            msg: format!("cannot read `{key}`: {e}"),
        })?;
        let t = view.load(device).map_err(|e| Error::Checkpoint {
            path,
            msg: format!("cannot load `{key}`: {e}"),
        })?;
        let t = t.to_dtype(dtype)?;
        self.release(range);
        Ok(t)
    }
}

impl TensorSource for BTreeMap<String, Tensor> {
    fn tensor(
        &self,
        canonical: &str,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let t = self.get(canonical).ok_or_else(|| Error::MissingTensor {
            path: "<memory>".into(),
            name: canonical.to_string(),
        })?;
        check_shape("<memory>", canonical, t.dims(), shape)?;
        Ok(t.to_dtype(dtype)?.to_device(device)?)
    }
}

/// How [`random_params_with`] draws a model's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Init {
    /// For tests and benchmarks: matrices `N(0, 0.02²)`, 1-D tensors `N(0, 0.1²)` (so zero
    /// biases and unit norms cannot hide bugs), as the golden fixtures do.
    #[default]
    Test,
    /// For a model trained from scratch, as the published towers are initialised
    /// (transformers' `PaliGemmaPreTrainedModel` / `SiglipPreTrainedModel._init_weights`):
    /// matrices `N(0, 0.02²)`, biases 0, LayerNorm scales 1, Gemma's RMSNorm weights 0 (its
    /// scale is `1 + w`), SigLIP's position embedding `N(0, 1/d_v)`. [`Init::Test`]'s random
    /// LayerNorm scales (`±0.1`) shrink every SigLIP block's input tenfold and leave its
    /// attention logits at the biases' constant, so a tower started there barely learns.
    Train,
}

/// What [`Init::Train`] puts in one tensor.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fill {
    Const(f32),
    Normal(f32),
}

/// [`Init::Train`]'s rule for the tensor `name` of `shape` (canonical LeRobot names).
fn train_fill(name: &str, shape: &[usize]) -> Fill {
    let vision = name.contains(".vision_tower.");
    if name.ends_with(".bias") {
        Fill::Const(0.0)
    } else if vision && (name.contains("layer_norm") || name.contains("post_layernorm")) {
        Fill::Const(1.0)
    } else if !vision && (name.ends_with("layernorm.weight") || name.ends_with(".norm.weight")) {
        Fill::Const(0.0)
    } else if name.ends_with("position_embedding.weight") {
        let d = shape.last().copied().unwrap_or(1).max(1);
        Fill::Normal((d as f32).powf(-0.5))
    } else {
        Fill::Normal(0.02)
    }
}

/// Random parameters for `cfg` drawn as [`Init::Test`] (see [`random_params_with`]).
pub fn random_params(
    cfg: &Pi0Config,
    seed: u64,
    device: &Device,
) -> Result<BTreeMap<String, Tensor>> {
    random_params_with(cfg, seed, device, Init::Test)
}

/// Random parameters for `cfg` under the initialisation `init`.
pub fn random_params_with(
    cfg: &Pi0Config,
    seed: u64,
    device: &Device,
    init: Init,
) -> Result<BTreeMap<String, Tensor>> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = BTreeMap::new();
    for (name, shape) in pi0::param_shapes(cfg, device)? {
        let n: usize = shape.iter().product();
        let fill = match init {
            Init::Test => Fill::Normal(if shape.len() == 1 { 0.1 } else { 0.02 }),
            Init::Train => train_fill(&name, &shape),
        };
        let data: Vec<f32> = match fill {
            Fill::Const(c) => vec![c; n],
            Fill::Normal(std) => {
                let dist = Normal::new(0f32, std).map_err(|e| Error::config(e.to_string()))?;
                (0..n).map(|_| dist.sample(&mut rng)).collect()
            }
        };
        out.insert(name, Tensor::from_vec(data, shape, device)?);
    }
    Ok(out)
}

/// AtVLA's new modules for a checkpoint `have` that lacks them (a plain π0, or an earlier
/// stage's export), to reach the sizes of `want`: register tokens, the crop-position MLP, the
/// box head. Only these may differ, each from 0 (absent) to its size. New tensors are f32:
///
/// - register tokens normal with std 10⁻⁶, timm's `VisionTransformer.init_weights` for `reg_token`;
/// - `fc1` of both MLPs PyTorch's `nn.Linear` default, `U(±1/√fan_in)` for weight and bias;
/// - `fc2` of both MLPs zero, so the crop-position term `e_b` starts at 0 and the box head at
///   the centred half-size box `σ(0)`: the pretrained policy's outputs are unchanged until
///   training moves them.
///
/// Returns the added keys.
pub fn add_modules(
    params: &mut BTreeMap<String, Tensor>,
    have: &Pi0Config,
    want: &Pi0Config,
    seed: u64,
    device: &Device,
) -> Result<Vec<String>> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal, Uniform};
    let mut base = want.clone();
    base.vision.num_registers = have.vision.num_registers;
    base.crop_pos_hidden = have.crop_pos_hidden;
    base.box_head_hidden = have.box_head_hidden;
    if base != *have {
        return Err(Error::config(
            "only register tokens, the crop-position MLP and the box head can be added to a \
             checkpoint; the rest of the model must match it",
        ));
    }
    for (what, h, w) in [
        (
            "register tokens",
            have.vision.num_registers,
            want.vision.num_registers,
        ),
        (
            "crop-position MLP width",
            have.crop_pos_hidden.unwrap_or(0),
            want.crop_pos_hidden.unwrap_or(0),
        ),
        (
            "box head width",
            have.box_head_hidden.unwrap_or(0),
            want.box_head_hidden.unwrap_or(0),
        ),
    ] {
        if h != 0 && h != w {
            return Err(Error::config(format!(
                "the checkpoint has {what} {h}, the configuration asks for {w}"
            )));
        }
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut added = Vec::new();
    for (name, shape) in pi0::param_shapes(want, device)? {
        if params.contains_key(&name) {
            continue;
        }
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.ends_with(crate::model::vision::REGISTER_TOKENS) {
            let d = Normal::new(0f32, 1e-6).map_err(|e| Error::config(e.to_string()))?;
            (0..n).map(|_| d.sample(&mut rng)).collect()
        } else if name.contains(".fc1.") {
            let fan_in = want_fan_in(want, &name)?;
            let b = 1.0 / (fan_in as f32).sqrt();
            let d = Uniform::new(-b, b).map_err(|e| Error::config(e.to_string()))?;
            (0..n).map(|_| d.sample(&mut rng)).collect()
        } else if name.contains(".fc2.") {
            vec![0.0; n]
        } else {
            return Err(Error::internal(format!(
                "`{name}` is missing from the checkpoint and is not an addable module"
            )));
        };
        params.insert(name.clone(), Tensor::from_vec(data, shape, device)?);
        added.push(name);
    }
    Ok(added)
}

/// `fan_in` of an added `fc1` (the MLP's input width).
fn want_fan_in(cfg: &Pi0Config, name: &str) -> Result<usize> {
    if name.starts_with(crate::model::crop_embedding::CROP_POS_MLP) {
        Ok(4)
    } else if name.starts_with(crate::model::box_head::BOX_HEAD) {
        Ok(cfg.llm.width)
    } else {
        Err(Error::internal(format!("no fan-in known for `{name}`")))
    }
}

/// Every parameter of `cfg` read from `weights` (canonical names), each in `dtype` or, when
/// `None`, in the dtype it has on disk: the frozen base of a fine-tune.
pub fn load_params(
    weights: &Weights,
    cfg: &Pi0Config,
    dtype: Option<DType>,
    device: &Device,
) -> Result<BTreeMap<String, Tensor>> {
    load_params_with(weights, cfg, &|_| dtype, device)
}

/// [`load_params`] with a dtype per canonical name (`None`: as stored): a trainer reads the
/// tensors it trains in f32 and the frozen rest in the base's dtype.
pub fn load_params_with(
    weights: &Weights,
    cfg: &Pi0Config,
    dtype_of: &dyn Fn(&str) -> Option<DType>,
    device: &Device,
) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    for (name, shape) in pi0::param_shapes(cfg, device)? {
        let dt = dtype_of(&name)
            .or_else(|| weights.dtype(&name))
            .unwrap_or(DType::F32);
        let t = weights.tensor(&name, &shape, dt, device)?;
        out.insert(name, t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_training_init_has_unit_norms_zero_biases_and_drawn_matrices() -> Result<()> {
        let mut cfg = Pi0Config::preset("tiny-atvla")?;
        cfg.box_head_hidden = Some(8);
        let d = Device::Cpu;
        let p = random_params_with(&cfg, 3, &d, Init::Train)?;
        let values = |k: &str| -> Result<Vec<f32>> { Ok(p[k].flatten_all()?.to_vec1()?) };
        // The one canonical key ending in `suffix` (the names are the checkpoint's).
        let key = |suffix: &str| -> String {
            let hits: Vec<&String> = p.keys().filter(|k| k.ends_with(suffix)).collect();
            assert_eq!(hits.len(), 1, "{suffix}: {hits:?}");
            hits[0].clone()
        };
        for (suffix, want) in [
            ("vision_model.encoder.layers.0.layer_norm1.weight", 1.0),
            ("vision_model.post_layernorm.weight", 1.0),
            ("vision_model.post_layernorm.bias", 0.0),
            ("language_model.layers.0.input_layernorm.weight", 0.0),
            ("language_model.norm.weight", 0.0),
            ("gemma_expert.model.norm.weight", 0.0),
            ("state_proj.bias", 0.0),
        ] {
            let k = key(suffix);
            assert!(values(&k)?.iter().all(|&v| v == want), "{k}");
        }
        // Every 1-D tensor is a bias or a norm (none is drawn), every matrix is drawn.
        for (k, t) in &p {
            let v = values(k)?;
            let constant = v.iter().all(|&x| x == v[0]);
            assert_eq!(constant, t.rank() == 1, "{k} {:?}", t.dims());
        }
        let pos = values(&key("embeddings.position_embedding.weight"))?;
        let rms = (pos.iter().map(|x| x * x).sum::<f32>() / pos.len() as f32).sqrt();
        let want = (cfg.vision.hidden_size as f32).powf(-0.5);
        assert!(
            (rms / want - 1.0).abs() < 0.15,
            "position rms {rms} vs {want}"
        );
        // The test initialisation is unchanged by the new option.
        let a = random_params(&cfg, 3, &d)?;
        let b = random_params_with(&cfg, 3, &d, Init::Test)?;
        for (k, t) in &a {
            assert_eq!(
                t.flatten_all()?.to_vec1::<f32>()?,
                b[k].flatten_all()?.to_vec1::<f32>()?
            );
        }
        Ok(())
    }

    #[test]
    fn add_modules_adds_exactly_the_new_tensors() -> Result<()> {
        let d = Device::Cpu;
        let have = Pi0Config::tiny();
        let mut want = Pi0Config::preset("tiny-atvla")?;
        want.action_horizon = have.action_horizon;
        want.box_head_hidden = Some(8);
        let mut params = random_params(&have, 1, &d)?;
        let before = params.clone();
        let added = add_modules(&mut params, &have, &want, 5, &d)?;
        let mut names: Vec<&str> = added.iter().map(String::as_str).collect();
        names.sort_unstable();
        let vision = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
        let mut expected = vec![
            "box_head.fc1.bias".to_string(),
            "box_head.fc1.weight".into(),
            "box_head.fc2.bias".into(),
            "box_head.fc2.weight".into(),
            "crop_pos_mlp.fc1.bias".into(),
            "crop_pos_mlp.fc1.weight".into(),
            "crop_pos_mlp.fc2.bias".into(),
            "crop_pos_mlp.fc2.weight".into(),
            format!("{vision}.embeddings.register_tokens"),
        ];
        expected.sort_unstable();
        assert_eq!(
            names,
            expected.iter().map(String::as_str).collect::<Vec<_>>()
        );
        for (k, t) in &before {
            let same = (t - &params[k])?.abs()?.sum_all()?.to_scalar::<f32>()?;
            assert_eq!(same, 0.0, "{k} changed");
        }
        let abs_max = |k: &str| -> Result<f32> {
            Ok(params[k].abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
        };
        assert_eq!(abs_max("crop_pos_mlp.fc2.weight")?, 0.0);
        assert_eq!(abs_max("box_head.fc2.bias")?, 0.0);
        let reg = abs_max(&format!("{vision}.embeddings.register_tokens"))?;
        assert!(reg > 0.0 && reg < 1e-5, "{reg}");
        let fc1 = abs_max("crop_pos_mlp.fc1.weight")?;
        assert!(fc1 > 0.1 && fc1 <= 0.5, "U(±1/√4): {fc1}");
        // The model loads with the added tensors.
        crate::model::Pi0Model::load(&params, &want, DType::F32, &d)?;

        // A size that differs from the checkpoint's, or any other change, is refused.
        let mut two = have.clone().with_registers(2);
        let mut p2 = random_params(&two, 1, &d)?;
        assert!(add_modules(&mut p2, &two, &want, 5, &d).is_err());
        two.vision.num_registers = 0;
        let mut wider = want.clone();
        wider.llm.mlp_dim *= 2;
        assert!(add_modules(&mut random_params(&two, 1, &d)?, &two, &wider, 5, &d).is_err());
        Ok(())
    }

    #[test]
    fn canonical_names() {
        assert_eq!(
            canonical_name(
                "model.paligemma_with_expert.paligemma.model.language_model.norm.weight"
            )
            .unwrap(),
            "paligemma_with_expert.paligemma.model.language_model.norm.weight"
        );
        assert_eq!(
            canonical_name("model.time_mlp_in.weight").unwrap(),
            "action_time_mlp_in.weight"
        );
        assert_eq!(
            canonical_name(
                "paligemma_with_expert.paligemma.vision_tower.vision_model.post_layernorm.bias"
            )
            .unwrap(),
            "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.bias"
        );
        assert!(
            canonical_name("model.paligemma_with_expert.gemma_expert.lm_head.weight").is_none()
        );
    }

    #[test]
    fn real_size_parameter_count() {
        let n: usize = pi0::param_shapes(&Pi0Config::pi0(), &candle_core::Device::Cpu)
            .unwrap()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        // π0 uses ≈3.24 B parameters (the π0 paper's 3.3 B; the unused expert lm_head is not counted).
        assert!((3.2e9..3.3e9).contains(&(n as f64)), "{n}");
    }
}
