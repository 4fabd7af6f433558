//! One sample as a safetensors file, so anyone can compare our samples with LeRobot's
//! (`atvla dataset sample`). Tensor names follow LeRobot's item keys:
//!
//! | name | dtype | shape |
//! |---|---|---|
//! | each camera key, e.g. `observation.images.image` | U8 | `[H, W, 3]` (HWC, native size); `[T, H, W, 3]` when the camera has delta_timestamps |
//! | each numeric feature, e.g. `observation.state`, `action` | F32 | `[D]`, or `[H, D]` for a chunked key |
//! | `{key}_is_pad` for each chunked key, e.g. `action_is_pad` | BOOL | `[H]` |
//! | `{key}.query_rows` for each chunked key: the global rows read after clamping | I64 | `[H]` |
//! | `index`, `episode_index`, `frame_index`, `task_index` | I64 | `[1]` |
//! | `timestamp` | F32 | `[1]` |
//!
//! The metadata holds `task` (the task string) and `source` (the dataset directory).

use std::collections::HashMap;

use safetensors::tensor::TensorView;
use safetensors::Dtype;

use crate::dataset::Sample;
use crate::error::{DatasetError, Result};

pub fn sample_to_safetensors(s: &Sample, source: &str) -> Result<Vec<u8>> {
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (k, frames) in &s.images {
        let (h, w, c) = frames
            .first()
            .map(|f| (f.height, f.width, atvla_types::CHANNELS))
            .unwrap_or((0, 0, 3));
        let data: Vec<u8> = frames.iter().flat_map(|f| f.data.iter().copied()).collect();
        let shape = if s.query_rows.contains_key(k) {
            vec![frames.len(), h, w, c]
        } else {
            vec![h, w, c]
        };
        owned.push((k.clone(), Dtype::U8, shape, data));
    }
    for (k, v) in &s.values {
        owned.push((
            k.clone(),
            Dtype::F32,
            v.shape.clone(),
            v.data.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ));
    }
    for (k, p) in &s.pads {
        owned.push((
            k.clone(),
            Dtype::BOOL,
            vec![p.len()],
            p.iter().map(|&b| b as u8).collect(),
        ));
    }
    for (k, q) in &s.query_rows {
        owned.push((
            format!("{k}.query_rows"),
            Dtype::I64,
            vec![q.len()],
            q.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ));
    }
    for (k, v) in [
        ("index", s.index),
        ("episode_index", s.episode_index),
        ("frame_index", s.frame_index),
        ("task_index", s.task_index),
    ] {
        owned.push((k.to_owned(), Dtype::I64, vec![1], v.to_le_bytes().to_vec()));
    }
    owned.push((
        "timestamp".into(),
        Dtype::F32,
        vec![1],
        s.timestamp.to_le_bytes().to_vec(),
    ));
    let views = owned
        .iter()
        .map(|(n, d, sh, b)| {
            TensorView::new(*d, sh.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| DatasetError::Invalid(format!("tensor {n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let meta: HashMap<String, String> = [
        ("task".to_owned(), s.task.clone()),
        ("source".to_owned(), source.to_owned()),
    ]
    .into();
    safetensors::serialize(views, Some(meta))
        .map_err(|e| DatasetError::Invalid(format!("safetensors: {e}")))
}
