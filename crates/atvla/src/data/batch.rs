//! The `atvla infer` inputs file: a safetensors file with documented tensor names, the same
//! names the golden fixtures use, so anyone can compare our actions with another implementation.
//!
//! | name | dtype | shape | notes |
//! |---|---|---|---|
//! | `inputs.images` | u8 | `[B, C, H, W, 3]` | RGB, HWC per camera; resized with pad to the model size when `H, W` differ |
//! | `inputs.image_masks` | u8 | `[B, C]` | optional (all 1); 0 = missing camera |
//! | `inputs.lang_tokens` | i64 / u32 | `[B, L]` | optional when a prompt is given on the command line |
//! | `inputs.lang_masks` | u8 | `[B, L]` | optional (all 1) |
//! | `inputs.state` | f32 / f64 | `[B, d]` | `d ≤ max_state_dim`, zero-padded |
//! | `inputs.noise` | f32 | `[B, H, A]` | optional fixed sampler noise |

use std::path::Path;

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};

use crate::config::Pi0Config;
use crate::data::image::{resize_with_pad, RgbImage};
use crate::data::tokenizer::PromptTokenizer;
use crate::error::{Error, Result};
use crate::model::PrefixInputs;

pub struct BatchInputs {
    pub prefix: PrefixInputs,
    /// `[B, max_state_dim]`, zero-padded.
    pub state: Tensor,
    pub noise: Option<Tensor>,
}

fn to_u8_mask(t: &Tensor, name: &str, shape: &[usize]) -> Result<Vec<Vec<bool>>> {
    if t.dims() != shape {
        return Err(Error::input(format!(
            "`{name}` has shape {:?}, expected {shape:?}",
            t.dims()
        )));
    }
    let v = t.to_dtype(DType::U8)?.to_vec2::<u8>()?;
    Ok(v.into_iter()
        .map(|r| r.into_iter().map(|x| x != 0).collect())
        .collect())
}

/// Converts a u8 HWC image to f32 CHW in `[-1, 1]` at `size × size` (resize with pad when needed).
pub fn image_to_model(img: &RgbImage, size: usize, device: &Device) -> Result<Tensor> {
    let (chw, _geometry) = resize_with_pad(img, size, size)?;
    Ok(Tensor::from_vec(chw.data, (3, size, size), device)?)
}

/// Pads a state vector to `dim` with zeros; errors on NaN/inf or when too long.
pub fn pad_state(state: &[f32], dim: usize) -> Result<Vec<f32>> {
    if state.len() > dim {
        return Err(Error::input(format!(
            "state has {} dims, the model takes at most {dim}",
            state.len()
        )));
    }
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(Error::input(format!(
            "state[{i}] is {} (NaN or infinite)",
            state[i]
        )));
    }
    let mut s = state.to_vec();
    s.resize(dim, 0.0);
    Ok(s)
}

pub fn load_inputs(
    path: &Path,
    cfg: &Pi0Config,
    tokenizer: Option<(&PromptTokenizer, &str)>,
    device: &Device,
) -> Result<BatchInputs> {
    let file = InputsFile::open(path)?;
    let (images, b, c) = images_of(&file, cfg.vision.image_size, device)?;
    let image_masks = match file.get("inputs.image_masks")? {
        Some(t) => to_u8_mask(&t, "inputs.image_masks", &[b, c])?,
        None => vec![vec![true; c]; b],
    };
    let (lang_tokens, lang_masks) = prompt_of(&file, tokenizer, b)?;
    Ok(BatchInputs {
        prefix: PrefixInputs {
            images,
            image_masks,
            lang_tokens,
            lang_masks,
        },
        state: state_of(&file, cfg, b, device)?,
        noise: noise_of(&file, cfg, b, device)?,
    })
}

/// Input tensor names; other tensors may ride along (golden files carry references), but a
/// misspelt input must not be silently ignored.
const KNOWN_INPUTS: [&str; 6] = [
    "inputs.images",
    "inputs.image_masks",
    "inputs.lang_tokens",
    "inputs.lang_masks",
    "inputs.state",
    "inputs.noise",
];

/// An opened inputs file whose `inputs.*` names are all known.
struct InputsFile {
    st: MmapedSafetensors,
    names: std::collections::HashSet<String>,
    path: String,
}

impl InputsFile {
    fn open(path: &Path) -> Result<Self> {
        let pstr = path.display().to_string();
        // SAFETY: read-only map; safetensors validates the header and byte ranges.
        let st = unsafe { MmapedSafetensors::new(path) }.map_err(|e| Error::Checkpoint {
            path: pstr.clone(),
            msg: format!("not a valid safetensors file: {e}"),
        })?;
        let names: std::collections::HashSet<String> =
            st.tensors().into_iter().map(|(n, _)| n).collect();
        let mut unknown: Vec<&String> = names
            .iter()
            .filter(|n| n.starts_with("inputs.") && !KNOWN_INPUTS.contains(&n.as_str()))
            .collect();
        unknown.sort();
        if let Some(u) = unknown.first() {
            return Err(Error::input(format!(
                "{pstr}: unknown input tensor `{u}` (known: {})",
                KNOWN_INPUTS.join(", ")
            )));
        }
        Ok(Self {
            st,
            names,
            path: pstr,
        })
    }

    /// Tensor `n` on the CPU, if the file has it.
    fn get(&self, n: &str) -> Result<Option<Tensor>> {
        if !self.names.contains(n) {
            return Ok(None);
        }
        let t = self
            .st
            .load(n, &Device::Cpu)
            .map_err(|e| Error::Checkpoint {
                path: self.path.clone(),
                msg: format!("cannot read `{n}`: {e}"),
            })?;
        Ok(Some(t))
    }
}

/// `inputs.images` `[B, C, H, W, 3]` u8 → per camera `[B, 3, size, size]` in `[-1, 1]`, with `B`
/// and `C`.
fn images_of(
    file: &InputsFile,
    size: usize,
    device: &Device,
) -> Result<(Vec<Tensor>, usize, usize)> {
    let images = file.get("inputs.images")?.ok_or_else(|| {
        Error::input(format!(
            "{}: missing tensor `inputs.images` [B, C, H, W, 3] u8",
            file.path
        ))
    })?;
    if images.dtype() != DType::U8 || images.rank() != 5 || images.dims()[4] != 3 {
        return Err(Error::input(format!(
            "`inputs.images` must be u8 [B, C, H, W, 3], got {:?} {:?}",
            images.dtype(),
            images.dims()
        )));
    }
    let (b, c, h, w) = (
        images.dims()[0],
        images.dims()[1],
        images.dims()[2],
        images.dims()[3],
    );
    let flat = images.flatten_all()?.to_vec1::<u8>()?;
    let per = h * w * 3;
    let mut per_cam: Vec<Vec<Tensor>> = vec![Vec::with_capacity(b); c];
    for bi in 0..b {
        for (ci, cam) in per_cam.iter_mut().enumerate() {
            let off = (bi * c + ci) * per;
            let img = RgbImage::new(h, w, flat[off..off + per].to_vec())?;
            cam.push(image_to_model(&img, size, device)?);
        }
    }
    let images = per_cam
        .iter()
        .map(|v| Tensor::stack(v, 0))
        .collect::<candle_core::Result<_>>()?;
    Ok((images, b, c))
}

/// Token ids and their validity masks, one row per batch row.
type Prompt = (Vec<Vec<u32>>, Vec<Vec<bool>>);

/// The prompt's tokens and masks for `b` rows: the command line's prompt through the tokenizer,
/// else `inputs.lang_tokens` (and `inputs.lang_masks`, default all valid).
fn prompt_of(
    file: &InputsFile,
    tokenizer: Option<(&PromptTokenizer, &str)>,
    b: usize,
) -> Result<Prompt> {
    if let Some((tok, prompt)) = tokenizer {
        let p = tok.encode(prompt)?;
        return Ok((vec![p.ids; b], vec![p.mask; b]));
    }
    let t = file.get("inputs.lang_tokens")?.ok_or_else(|| {
        Error::input("no prompt: give `inputs.lang_tokens` in the file or a prompt and a tokenizer")
    })?;
    if t.rank() != 2 || t.dims()[0] != b {
        return Err(Error::input(format!(
            "`inputs.lang_tokens` must be [{b}, L], got {:?}",
            t.dims()
        )));
    }
    let l = t.dims()[1];
    let ids = t.to_dtype(DType::I64)?.to_vec2::<i64>()?;
    let ids: Vec<Vec<u32>> = ids
        .into_iter()
        .map(|r| {
            r.into_iter()
                .map(|x| {
                    u32::try_from(x)
                        .map_err(|_| Error::input(format!("negative or huge token id {x}")))
                })
                .collect::<Result<Vec<u32>>>()
        })
        .collect::<Result<_>>()?;
    let masks = match file.get("inputs.lang_masks")? {
        Some(m) => to_u8_mask(&m, "inputs.lang_masks", &[b, l])?,
        None => vec![vec![true; l]; b],
    };
    Ok((ids, masks))
}

/// `inputs.state` `[B, d]`, each row zero-padded to `max_state_dim`.
fn state_of(file: &InputsFile, cfg: &Pi0Config, b: usize, device: &Device) -> Result<Tensor> {
    let state = file.get("inputs.state")?.ok_or_else(|| {
        Error::input(format!(
            "{}: missing tensor `inputs.state` [B, d]",
            file.path
        ))
    })?;
    if state.rank() != 2 || state.dims()[0] != b {
        return Err(Error::input(format!(
            "`inputs.state` must be [{b}, d], got {:?}",
            state.dims()
        )));
    }
    let rows = state.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut padded = Vec::with_capacity(b * cfg.max_state_dim);
    for (i, r) in rows.iter().enumerate() {
        padded.extend(
            pad_state(r, cfg.max_state_dim)
                .map_err(|e| Error::input(format!("inputs.state row {i}: {e}")))?,
        );
    }
    Ok(Tensor::from_vec(padded, (b, cfg.max_state_dim), device)?)
}

/// `inputs.noise` `[B, H, A]`, the sampler's fixed noise, when the file has it.
fn noise_of(
    file: &InputsFile,
    cfg: &Pi0Config,
    b: usize,
    device: &Device,
) -> Result<Option<Tensor>> {
    let Some(n) = file.get("inputs.noise")? else {
        return Ok(None);
    };
    let want = [b, cfg.action_horizon, cfg.max_action_dim];
    if n.dims() != want {
        return Err(Error::input(format!(
            "`inputs.noise` has shape {:?}, expected {want:?}",
            n.dims()
        )));
    }
    Ok(Some(n.to_dtype(DType::F32)?.to_device(device)?))
}
