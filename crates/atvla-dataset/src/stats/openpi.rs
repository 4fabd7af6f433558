//! openpi's convention: `RunningStats` over every H-step training sample
//! (`src/openpi/shared/normalize.py`, `scripts/compute_norm_stats.py`).

use std::collections::BTreeMap;

use serde_json::{json, Value};

use crate::chunk::{chunk_delta_timestamps, delta_indices, query_indices, DEFAULT_TOLERANCE_S};
use crate::dataset::LeRobotDataset;
use crate::error::{DatasetError, Result};

use super::*;
/// openpi's `RunningStats` for one key.
#[derive(Debug, Clone, Default)]
pub struct OpenpiRunningStats {
    count: usize,
    mean: Vec<f32>,
    mean_sq: Vec<f32>,
    min: Vec<f32>,
    max: Vec<f32>,
    hist: Vec<Vec<f64>>,
    edges: Vec<Vec<f32>>,
}

/// openpi's `NormStats`.
#[derive(Debug, Clone, PartialEq)]
pub struct NormStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
}

impl OpenpiRunningStats {
    /// One `update(batch.reshape(-1, d))`: `batch` is row-major `[n, d]`.
    pub fn update(&mut self, batch: &[f32], d: usize) -> std::result::Result<(), String> {
        if d == 0 || batch.is_empty() || !batch.len().is_multiple_of(d) {
            return Err(format!(
                "batch of {} values is not rows of {d}",
                batch.len()
            ));
        }
        let n = batch.len() / d;
        let col_min = |j: usize| {
            batch
                .iter()
                .skip(j)
                .step_by(d)
                .copied()
                .fold(f32::INFINITY, f32::min)
        };
        let col_max = |j: usize| {
            batch
                .iter()
                .skip(j)
                .step_by(d)
                .copied()
                .fold(f32::NEG_INFINITY, f32::max)
        };
        if self.count == 0 {
            self.mean = mean_f32(batch, d, false);
            self.mean_sq = mean_f32(batch, d, true);
            self.min = (0..d).map(col_min).collect();
            self.max = (0..d).map(col_max).collect();
            self.hist = vec![vec![0.0; BINS]; d];
            self.edges = (0..d)
                .map(|j| linspace_f32(self.min[j] - 1e-10, self.max[j] + 1e-10, BINS + 1))
                .collect();
        } else {
            if d != self.mean.len() {
                return Err(format!(
                    "vectors of {d} after vectors of {}",
                    self.mean.len()
                ));
            }
            let mut changed = false;
            for j in 0..d {
                let (lo, hi) = (col_min(j), col_max(j));
                changed |= lo < self.min[j] || hi > self.max[j];
                self.min[j] = self.min[j].min(lo);
                self.max[j] = self.max[j].max(hi);
            }
            if changed {
                // openpi re-bins onto linspace(min, max) and moves each old bin's count to where
                // its left edge falls (`np.histogram(old_edges[:-1], weights=old_hist)`).
                for j in 0..d {
                    let new_edges = linspace_f32(self.min[j], self.max[j], BINS + 1);
                    let mut h = vec![0.0; BINS];
                    for (i, &c) in self.hist[j].iter().enumerate() {
                        if let Some(b) = bin_of(&new_edges, self.edges[j][i] as f64) {
                            h[b] += c;
                        }
                    }
                    self.hist[j] = h;
                    self.edges[j] = new_edges;
                }
            }
        }
        self.count += n;
        let bm = mean_f32(batch, d, false);
        let bsq = mean_f32(batch, d, true);
        let w = (n as f64 / self.count as f64) as f32;
        for j in 0..d {
            self.mean[j] += (bm[j] - self.mean[j]) * w;
            self.mean_sq[j] += (bsq[j] - self.mean_sq[j]) * w;
        }
        for row in batch.chunks_exact(d) {
            for (j, &x) in row.iter().enumerate() {
                if let Some(b) = bin_of(&self.edges[j], x as f64) {
                    self.hist[j][b] += 1.0;
                }
            }
        }
        Ok(())
    }

    pub fn count(&self) -> usize {
        self.count
    }

    pub fn finish(&self) -> std::result::Result<NormStats, String> {
        if self.count < 2 {
            return Err("cannot compute statistics for less than 2 vectors".into());
        }
        let std = self
            .mean
            .iter()
            .zip(&self.mean_sq)
            .map(|(&m, &s)| (s - m * m).max(0.0).sqrt() as f64)
            .collect();
        let q = |p: f64| -> Vec<f64> {
            let target = p * self.count as f64;
            self.hist
                .iter()
                .zip(&self.edges)
                .map(|(h, e)| e[searchsorted(&cumsum(h), target).min(BINS)] as f64)
                .collect()
        };
        Ok(NormStats {
            mean: self.mean.iter().map(|&v| v as f64).collect(),
            std,
            q01: q(0.01),
            q99: q(0.99),
        })
    }
}

/// `norm_stats.json` as openpi writes it.
pub fn norm_stats_json(stats: &BTreeMap<String, NormStats>) -> Value {
    let m: serde_json::Map<String, Value> = stats
        .iter()
        .map(|(k, s)| {
            (
                k.clone(),
                json!({"mean": s.mean, "std": s.std, "q01": s.q01, "q99": s.q99}),
            )
        })
        .collect();
    json!({ "norm_stats": m })
}

/// openpi's `compute_norm_stats` over the whole dataset in index order: `state` from
/// `state_key` (one frame) and `actions` from `action_key` as `horizon`-step chunks, with
/// LeRobot's clamping at episode ends.
pub fn openpi_norm_stats(
    ds: &LeRobotDataset,
    state_key: &str,
    action_key: &str,
    horizon: usize,
    progress: Progress,
) -> Result<BTreeMap<String, NormStats>> {
    let vec_of = |k: &str| {
        ds.vectors
            .get(k)
            .ok_or_else(|| DatasetError::UnknownFeature(k.to_owned()))
    };
    let (sd, state) = vec_of(state_key)?;
    let (ad, action) = vec_of(action_key)?;
    let deltas = delta_indices(
        action_key,
        &chunk_delta_timestamps(horizon, ds.fps()),
        ds.fps(),
        DEFAULT_TOLERANCE_S,
    )?;
    let mut s_stats = OpenpiRunningStats::default();
    let mut a_stats = OpenpiRunningStats::default();
    let mut chunk = Vec::with_capacity(horizon * ad);
    let n = ds.len();
    for i in 0..n {
        let ep = ds.episode(ds.episode_index[i])?;
        s_stats
            .update(&state[i * sd..(i + 1) * sd], *sd)
            .map_err(DatasetError::Invalid)?;
        let (q, _) = query_indices(ds.index[i], ep.from, ep.to, &deltas);
        chunk.clear();
        for r in q {
            let r = r as usize;
            chunk.extend_from_slice(&action[r * ad..(r + 1) * ad]);
        }
        a_stats.update(&chunk, *ad).map_err(DatasetError::Invalid)?;
        progress(i + 1, n);
    }
    let mut out = BTreeMap::new();
    out.insert(
        "state".to_owned(),
        s_stats.finish().map_err(DatasetError::Invalid)?,
    );
    out.insert(
        "actions".to_owned(),
        a_stats.finish().map_err(DatasetError::Invalid)?,
    );
    Ok(out)
}
