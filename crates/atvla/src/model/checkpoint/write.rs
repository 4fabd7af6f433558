//! Writing checkpoints: `model.safetensors` streamed one tensor at a time, each made as it is
//! written, in the key set LeRobot's strict loader expects.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::{dtype_name, embed_key, CheckpointLayout, BASE_DTYPE_KEY, EXPERT_LM_HEAD, LM_HEAD};
use crate::error::{Error, Result};
use crate::model::pi0;

/// How a [`ToWrite`] tensor is made when its bytes are written.
pub enum Make<'a> {
    Tensor(Box<dyn Fn() -> Result<Tensor> + 'a>),
    /// Zero bytes, never materialised as a tensor.
    Zeros,
}

/// One tensor of a checkpoint to write: its canonical name, the dtype and shape it is written
/// in, and how to make it. `make` runs when the tensor's bytes are written, so an export that
/// merges adapters holds one merged tensor at a time rather than a second model.
pub struct ToWrite<'a> {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub make: Make<'a>,
}

impl<'a> ToWrite<'a> {
    /// A tensor already in memory, written in `dtype`.
    pub fn held(name: &str, t: &'a Tensor, dtype: DType) -> Self {
        Self {
            name: name.to_string(),
            dtype,
            shape: t.dims().to_vec(),
            make: Make::Tensor(Box::new(move || Ok(t.clone()))),
        }
    }
}

/// Writes `params` (canonical names) as `model.safetensors` in `layout`.
///
/// The file carries the full key set of the reference's state dict, so LeRobot's strict
/// `load_state_dict` accepts it (a missing key there silently falls back to random weights):
/// the tied embedding under both `embed_tokens` and `lm_head`, and a zero expert `lm_head`.
pub fn save(
    params: &BTreeMap<String, Tensor>,
    layout: CheckpointLayout,
    dtype: DType,
    path: &Path,
) -> Result<()> {
    let plan = params
        .iter()
        .map(|(name, t)| ToWrite::held(name, t, dtype))
        .collect();
    save_plan(plan, layout, dtype, path)
}

/// [`save`] for tensors made as they are written, each in its own dtype; `base` is recorded
/// as the frozen base's dtype ([`Weights::base_dtype`](super::Weights::base_dtype)).
pub fn save_plan(
    plan: Vec<ToWrite<'_>>,
    layout: CheckpointLayout,
    base: DType,
    path: &Path,
) -> Result<()> {
    let embed = embed_key();
    let find = |name: &str| plan.iter().find(|t| t.name == name);
    let mut entries: Vec<(String, &ToWrite<'_>)> = Vec::with_capacity(plan.len() + 2);
    for t in &plan {
        if t.name == embed {
            entries.push((layout.disk_name(LM_HEAD), t));
        }
        entries.push((layout.disk_name(&t.name), t));
    }
    let expert_head = find(&embed).map(|e| {
        let de = find(&format!("{}.norm.weight", pi0::EXPERT))
            .map(|n| n.shape[0])
            .unwrap_or(0);
        // Unused by π0: in the base's dtype whatever the embedding's, written as zero bytes.
        ToWrite {
            name: EXPERT_LM_HEAD.to_string(),
            dtype: base,
            shape: vec![e.shape[0], de],
            make: Make::Zeros,
        }
    });
    if let Some(h) = &expert_head {
        entries.push((layout.disk_name(EXPERT_LM_HEAD), h));
    }
    // Widest dtype first, as the safetensors crate orders them: every tensor's data starts at
    // a multiple of its element size, whatever mix of dtypes precedes it.
    entries.sort_by(|a, b| {
        (std::cmp::Reverse(a.1.dtype.size_in_bytes()), &a.0)
            .cmp(&(std::cmp::Reverse(b.1.dtype.size_in_bytes()), &b.0))
    });
    let name = dtype_name(base)
        .ok_or_else(|| Error::config(format!("a base dtype of {base:?} is not a float")))?;
    write_safetensors(&entries, name, path)
}

/// The safetensors format (an 8-byte little-endian header length, the JSON header padded with
/// spaces to 8 bytes, then each tensor's little-endian bytes in the header's order), written
/// one tensor at a time into `path.partial`, renamed to `path` once complete: a failure leaves
/// no file that looks whole. Not `safetensors::serialize_to_file`: its `View::data` cannot
/// fail, and making a tensor here can (a read of the base, a merge).
fn write_safetensors(entries: &[(String, &ToWrite<'_>)], base: &str, path: &Path) -> Result<()> {
    let mut partial = path.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    let written = write_safetensors_to(entries, base, &partial).and_then(|()| {
        std::fs::rename(&partial, path).map_err(|e| Error::Checkpoint {
            path: path.display().to_string(),
            msg: format!("cannot rename {} into place: {e}", partial.display()),
        })
    });
    if written.is_err() {
        let _ = std::fs::remove_file(&partial);
    }
    written
}

/// The error of a failed write to `path`.
fn write_error(path: &str, e: std::io::Error) -> Error {
    Error::Checkpoint {
        path: path.to_string(),
        msg: format!("cannot write: {e}"),
    }
}

/// [`write_safetensors`] into `path` itself: the header, then each tensor's bytes in order.
fn write_safetensors_to(entries: &[(String, &ToWrite<'_>)], base: &str, path: &Path) -> Result<()> {
    use std::io::Write;
    let pstr = path.display().to_string();
    let io = |e: std::io::Error| write_error(&pstr, e);
    let head = header(entries, base, &pstr)?;
    let file = std::fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 22, file);
    w.write_all(&(head.len() as u64).to_le_bytes())
        .map_err(io)?;
    w.write_all(&head).map_err(io)?;
    let mut buf = Vec::with_capacity(1 << 19);
    for (name, t) in entries {
        match &t.make {
            Make::Zeros => {
                let len = t.shape.iter().product::<usize>() * t.dtype.size_in_bytes();
                write_zeros(&mut w, &mut buf, len, &pstr)?;
            }
            Make::Tensor(make) => write_tensor(&mut w, &mut buf, name, t, make.as_ref(), &pstr)?,
        }
    }
    w.flush().map_err(io)?;
    Ok(())
}

/// The header of a file holding `entries` in order: `__metadata__` recording the base dtype
/// `base`, then each tensor's dtype, shape and byte range, as JSON padded with spaces to a
/// multiple of 8 bytes (so the data that follows starts aligned). A name planned twice is
/// refused.
fn header(entries: &[(String, &ToWrite<'_>)], base: &str, pstr: &str) -> Result<Vec<u8>> {
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::json!({ BASE_DTYPE_KEY: base }),
    );
    let mut offset = 0usize;
    for (name, t) in entries {
        let dt = dtype_name(t.dtype).ok_or_else(|| {
            Error::config(format!(
                "`{name}`: checkpoints hold float tensors, not {:?}",
                t.dtype
            ))
        })?;
        let len = t.shape.iter().product::<usize>() * t.dtype.size_in_bytes();
        let entry = serde_json::json!({
            "dtype": dt, "shape": t.shape, "data_offsets": [offset, offset + len]
        });
        if header.insert(name.clone(), entry).is_some() {
            return Err(Error::Checkpoint {
                path: pstr.to_string(),
                msg: format!("`{name}` planned twice"),
            });
        }
        offset += len;
    }
    let mut head = serde_json::to_vec(&header).map_err(|e| Error::Checkpoint {
        path: pstr.to_string(),
        msg: format!("cannot write the header: {e}"),
    })?;
    head.resize(head.len().div_ceil(8) * 8, b' ');
    Ok(head)
}

/// `len` zero bytes (a [`Make::Zeros`] tensor), written from `buf` at most 512 KiB at a time.
fn write_zeros(
    w: &mut std::io::BufWriter<std::fs::File>,
    buf: &mut Vec<u8>,
    len: usize,
    pstr: &str,
) -> Result<()> {
    use std::io::Write;
    let mut left = len;
    buf.clear();
    buf.resize(left.min(1 << 19), 0);
    while left > 0 {
        let n = left.min(buf.len());
        w.write_all(&buf[..n]).map_err(|e| write_error(pstr, e))?;
        left -= n;
    }
    Ok(())
}

/// Tensor `name` as `make` makes it, in the dtype `t` plans and checked against its planned
/// shape, written little-endian straight from its storage in 64 Ki-value chunks through
/// `buf`: no second copy of it.
fn write_tensor(
    w: &mut std::io::BufWriter<std::fs::File>,
    buf: &mut Vec<u8>,
    name: &str,
    t: &ToWrite<'_>,
    make: &dyn Fn() -> Result<Tensor>,
    pstr: &str,
) -> Result<()> {
    use std::io::Write;
    let io = |e: std::io::Error| write_error(pstr, e);
    let x = make()?
        .to_dtype(t.dtype)?
        .to_device(&Device::Cpu)?
        .contiguous()?;
    if x.dims() != t.shape.as_slice() {
        return Err(Error::Checkpoint {
            path: pstr.to_string(),
            msg: format!("`{name}` is {:?}, planned as {:?}", x.dims(), t.shape),
        });
    }
    let (storage, layout) = x.storage_and_layout();
    let (start, n) = (layout.start_offset(), x.elem_count());
    macro_rules! put {
        ($v:expr) => {
            for chunk in $v[start..start + n].chunks(1 << 16) {
                buf.clear();
                buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
                w.write_all(buf).map_err(io)?;
            }
        };
    }
    match &*storage {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => put!(v),
        candle_core::Storage::Cpu(candle_core::CpuStorage::F64(v)) => put!(v),
        candle_core::Storage::Cpu(candle_core::CpuStorage::BF16(v)) => put!(v),
        candle_core::Storage::Cpu(candle_core::CpuStorage::F16(v)) => put!(v),
        _ => {
            return Err(Error::Checkpoint {
                path: pstr.to_string(),
                msg: format!("`{name}`: not a float tensor in host memory"),
            })
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use crate::config::Pi0Config;
    use crate::model::checkpoint::{random_params, TensorSource, Weights};

    /// The streamed writer against the `safetensors` crate's reader: mixed dtypes keep their
    /// exact values, the tied `lm_head` and the zero expert head are there, the header is
    /// 8-byte aligned, the base's dtype is the recorded one (else the narrowest stored), every
    /// tensor is aligned to its element size, and a tensor made at another shape than planned
    /// or a name planned twice is refused by name.
    #[test]
    fn save_plan_writes_mixed_dtypes_exactly() -> Result<()> {
        let d = Device::Cpu;
        let cfg = Pi0Config::tiny();
        let params = random_params(&cfg, 7, &d)?;
        let state = format!("{}.weight", "state_proj");
        let plan: Vec<ToWrite<'_>> = params
            .iter()
            .map(|(k, t)| {
                let dt = if *k == state { DType::F32 } else { DType::BF16 };
                ToWrite::held(k, t, dt)
            })
            .collect();
        let dir = tempfile::tempdir().map_err(|e| Error::config(e.to_string()))?;
        let path = dir.path().join("model.safetensors");
        save_plan(plan, CheckpointLayout::LeRobot, DType::BF16, &path)?;

        let bytes = std::fs::read(&path).map_err(|e| Error::config(e.to_string()))?;
        let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        assert_eq!(n % 8, 0, "header length {n}");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("a valid file");
        assert_eq!(
            st.len(),
            params.len() + 2,
            "tied lm_head and the expert head"
        );
        for (k, t) in &params {
            let view = st.tensor(&format!("model.{k}")).expect("written");
            assert_eq!(view.shape(), t.dims(), "{k}");
            let want_dt = if *k == state {
                safetensors::Dtype::F32
            } else {
                safetensors::Dtype::BF16
            };
            assert_eq!(view.dtype(), want_dt, "{k}");
        }
        let w = Weights::open(&path)?;
        assert_eq!(w.base_dtype(), Some(DType::BF16));
        for (k, t) in &params {
            let got = w.tensor(k, t.dims(), DType::F32, &d)?.flatten_all()?;
            let want = if *k == state {
                t.clone()
            } else {
                t.to_dtype(DType::BF16)?.to_dtype(DType::F32)?
            };
            assert_eq!(
                got.to_vec1::<f32>()?,
                want.flatten_all()?.to_vec1::<f32>()?,
                "{k}"
            );
        }
        let head = st
            .tensor(&format!("model.{EXPERT_LM_HEAD}"))
            .expect("expert head");
        assert!(head.data().iter().all(|&b| b == 0));

        save(&params, CheckpointLayout::OpenPi, DType::F32, &path)?;
        assert_eq!(Weights::open(&path)?.base_dtype(), Some(DType::F32));
        let bad = vec![ToWrite {
            name: state.clone(),
            dtype: DType::F32,
            shape: vec![3, 3],
            make: Make::Tensor(Box::new(|| {
                Ok(Tensor::zeros((2, 3), DType::F32, &Device::Cpu)?)
            })),
        }];
        let err = save_plan(bad, CheckpointLayout::OpenPi, DType::F32, &path).expect_err("shape");
        assert!(err.to_string().contains("state_proj.weight"), "{err}");
        // The failed write left the previous file whole and no partial one.
        assert_eq!(Weights::open(&path)?.base_dtype(), Some(DType::F32));
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .map_err(|e| Error::config(e.to_string()))?
            .filter_map(|e| e.ok().map(|e| e.file_name()))
            .collect();
        assert_eq!(names, ["model.safetensors"]);

        // Every tensor trained in f32: the recorded base dtype still says bf16.
        let plan = params
            .iter()
            .map(|(k, t)| ToWrite::held(k, t, DType::F32))
            .collect();
        save_plan(plan, CheckpointLayout::OpenPi, DType::BF16, &path)?;
        assert_eq!(Weights::open(&path)?.base_dtype(), Some(DType::BF16));
        let bytes = std::fs::read(&path).map_err(|e| Error::config(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("a valid file");
        let head = st.tensor(EXPERT_LM_HEAD).expect("expert head");
        assert_eq!(
            head.dtype(),
            safetensors::Dtype::BF16,
            "in the base's dtype"
        );

        // A file without the record (another writer's): the narrowest dtype stored.
        let mixed: HashMap<String, Tensor> = params
            .iter()
            .map(|(k, t)| {
                let dt = if *k == state { DType::BF16 } else { DType::F32 };
                Ok((k.clone(), t.to_dtype(dt)?))
            })
            .collect::<Result<_>>()?;
        candle_core::safetensors::save(&mixed, &path)?;
        assert_eq!(Weights::open(&path)?.base_dtype(), Some(DType::BF16));

        // Mixed element sizes: each tensor's data starts at a multiple of its size.
        let odd = Tensor::ones(3, DType::F32, &d)?;
        let even = Tensor::ones(2, DType::F32, &d)?;
        let plan = vec![
            ToWrite::held("a", &odd, DType::BF16),
            ToWrite::held("b", &even, DType::F32),
            ToWrite::held("c", &odd, DType::F64),
        ];
        save_plan(plan, CheckpointLayout::OpenPi, DType::BF16, &path)?;
        let bytes = std::fs::read(&path).map_err(|e| Error::config(e.to_string()))?;
        let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("a valid file");
        for (name, view) in st.tensors() {
            let at = view.data().as_ptr() as usize - bytes[8 + n..].as_ptr() as usize;
            assert_eq!(at % (view.dtype().bitsize() / 8), 0, "{name} at {at}");
        }
        let twice = vec![
            ToWrite::held("a", &odd, DType::F32),
            ToWrite::held("a", &even, DType::F32),
        ];
        let err = save_plan(twice, CheckpointLayout::OpenPi, DType::F32, &path).expect_err("dup");
        assert!(err.to_string().contains("planned twice"), "{err}");
        Ok(())
    }
}
