//! Normalisation statistics in the two conventions policies are trained with.
//!
//! * openpi (`src/openpi/shared/normalize.py::RunningStats`, driven by
//!   `scripts/compute_norm_stats.py`): one update per training sample, so every H-step action
//!   chunk is counted (each frame about H times, the repeated end-of-episode actions included);
//!   population std from running E[x] and E[x²]; q01/q99 read off 5000-bin histograms without
//!   interpolation.
//! * LeRobot (`src/lerobot/datasets/compute_stats.py` @ 0.6.1): per-frame statistics of each
//!   episode (`compute_episode_stats`, `RunningQuantileStats` with interpolated quantiles), then
//!   `aggregate_stats`: count-weighted means and quantiles, parallel-variance std.
//!
//! Arithmetic follows numpy's dtypes: float32 data gives float32 edges, means and std (NEP 50
//! keeps Python scalars weak), the aggregation and interpolated quantiles are float64.

use std::collections::BTreeMap;

use serde_json::{json, Value};

use crate::chunk::{chunk_delta_timestamps, delta_indices, query_indices, DEFAULT_TOLERANCE_S};
use crate::dataset::LeRobotDataset;
use crate::error::{DatasetError, Result};
use crate::info::FeatureKind;

const BINS: usize = 5000;

/// `np.linspace(start, stop, n)` for float32 `start`/`stop`: evaluated in float32.
fn linspace_f32(start: f32, stop: f32, n: usize) -> Vec<f32> {
    let div = (n - 1) as f32;
    let step = (stop - start) / div;
    let mut y: Vec<f32> = if step == 0.0 {
        (0..n).map(|i| i as f32 / div * (stop - start)).collect()
    } else {
        (0..n).map(|i| i as f32 * step).collect()
    };
    for v in &mut y {
        *v += start;
    }
    if let Some(l) = y.last_mut() {
        *l = stop;
    }
    y
}

/// Bin of `x` as `np.histogram` assigns it with explicit edges: `edges[i] <= x < edges[i+1]`,
/// the last bin closed; `None` outside `[edges[0], edges[n]]`.
fn bin_of(edges: &[f32], x: f64) -> Option<usize> {
    let n = edges.len() - 1;
    if !(x >= edges[0] as f64 && x <= edges[n] as f64) {
        return None;
    }
    let below = edges[..n].partition_point(|&e| (e as f64) <= x);
    Some(below.saturating_sub(1).min(n - 1))
}

/// `np.searchsorted(cumsum, target)` (side left).
fn searchsorted(cumsum: &[f64], target: f64) -> usize {
    cumsum.partition_point(|&c| c < target)
}

fn cumsum(h: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    h.iter()
        .map(|&c| {
            acc += c;
            acc
        })
        .collect()
}

/// Column means of a row-major `[n, d]` float32 batch, summed row after row in float32 as
/// numpy's axis-0 reduction does.
fn mean_f32(batch: &[f32], d: usize, sq: bool) -> Vec<f32> {
    let n = batch.len() / d;
    let mut s = vec![0f32; d];
    for row in batch.chunks_exact(d) {
        for (a, &x) in s.iter_mut().zip(row) {
            *a += if sq { x * x } else { x };
        }
    }
    s.iter().map(|&v| v / n as f32).collect()
}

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

/// The quantiles LeRobot reports (`DEFAULT_QUANTILES`).
pub const LEROBOT_QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// One feature's statistics in LeRobot's convention, per component.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    /// In `LEROBOT_QUANTILES` order.
    pub quantiles: Vec<Vec<f64>>,
    /// The dtype `std` is held in (squared in it when aggregated).
    pub precision: Precision,
    /// The dtype of each quantile vector: numpy builds it from the per-component results,
    /// float32 edges where no component was interpolated, float64 otherwise.
    pub quantile_precision: Vec<Precision>,
}

/// The dtype numpy computes a feature's statistics in: float32 for float32 and uint8 (image)
/// data, float64 for int64 columns (`np.result_type(dtype, np.float32)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F32,
    F64,
}

impl Precision {
    /// Rounds an f64 result to the working dtype; one f64 op then rounding equals the f32 op.
    fn r(self, x: f64) -> f64 {
        match self {
            Precision::F32 => x as f32 as f64,
            Precision::F64 => x,
        }
    }
}

/// `np.linspace(start, stop, n)` evaluated in the working dtype.
fn linspace_p(p: Precision, start: f64, stop: f64, n: usize) -> Vec<f64> {
    let div = (n - 1) as f64;
    let delta = p.r(stop - start);
    let step = p.r(delta / div);
    let mut y: Vec<f64> = if step == 0.0 {
        (0..n).map(|i| p.r(p.r(i as f64 / div) * delta)).collect()
    } else {
        (0..n).map(|i| p.r(i as f64 * step)).collect()
    };
    for v in &mut y {
        *v = p.r(*v + start);
    }
    if let Some(l) = y.last_mut() {
        *l = stop;
    }
    y
}

fn bin_of_f64(edges: &[f64], x: f64) -> Option<usize> {
    let n = edges.len() - 1;
    if !(x >= edges[0] && x <= edges[n]) {
        return None;
    }
    Some(
        edges[..n]
            .partition_point(|&e| e <= x)
            .saturating_sub(1)
            .min(n - 1),
    )
}

/// `get_feature_stats` of one episode: `rows` is row-major `[n, d]` (already in the working
/// dtype's values); `count` is what LeRobot records as the sample count (rows for vectors,
/// frames for images).
pub fn episode_feature_stats(rows: &[f64], d: usize, count: u64, p: Precision) -> FeatureStats {
    let n = rows.len() / d;
    let col = |j: usize| rows.iter().skip(j).step_by(d).copied();
    let min: Vec<f64> = (0..d)
        .map(|j| col(j).fold(f64::INFINITY, f64::min))
        .collect();
    let max: Vec<f64> = (0..d)
        .map(|j| col(j).fold(f64::NEG_INFINITY, f64::max))
        .collect();
    // Axis-0 means, accumulated row after row in the working dtype.
    let mean_of = |sq: bool| -> Vec<f64> {
        (0..d)
            .map(|j| {
                p.r(col(j).fold(0.0, |a, x| p.r(a + if sq { p.r(x * x) } else { x })) / n as f64)
            })
            .collect()
    };
    let mean = mean_of(false);
    if n < 2 {
        // `_compute_basic_stats`: numpy std, quantiles equal to the mean.
        let std = (0..d)
            .map(|j| p.r((col(j).map(|x| (x - mean[j]).powi(2)).sum::<f64>() / n as f64).sqrt()))
            .collect();
        return FeatureStats {
            min,
            max,
            std,
            count,
            quantiles: vec![mean.clone(); 5],
            mean,
            precision: p,
            quantile_precision: vec![p; 5],
        };
    }
    let msq = mean_of(true);
    let std = (0..d)
        .map(|j| p.r(p.r(msq[j] - p.r(mean[j] * mean[j])).max(0.0).sqrt()))
        .collect();
    let mut quantiles = vec![Vec::with_capacity(d); LEROBOT_QUANTILES.len()];
    let mut quantile_precision = vec![p; LEROBOT_QUANTILES.len()];
    for j in 0..d {
        let edges = linspace_p(p, p.r(min[j] - 1e-10), p.r(max[j] + 1e-10), BINS + 1);
        let mut h = vec![0.0; BINS];
        for x in col(j) {
            if let Some(b) = bin_of_f64(&edges, x) {
                h[b] += 1.0;
            }
        }
        let cs = cumsum(&h);
        for (qi, (_, q)) in LEROBOT_QUANTILES.iter().enumerate() {
            let (v, interpolated) = interpolated_quantile(&cs, &edges, q * n as f64, p);
            if interpolated {
                quantile_precision[qi] = Precision::F64;
            }
            quantiles[qi].push(v);
        }
    }
    FeatureStats {
        min,
        max,
        mean,
        std,
        count,
        quantiles,
        precision: p,
        quantile_precision,
    }
}

/// `RunningQuantileStats._compute_single_quantile`: linear inside the bin.
/// Returns the value and whether it was interpolated (a float64) rather than an edge.
fn interpolated_quantile(cs: &[f64], edges: &[f64], target: f64, p: Precision) -> (f64, bool) {
    let idx = searchsorted(cs, target);
    if idx == 0 {
        return (edges[0], false);
    }
    if idx >= cs.len() {
        return (edges[edges.len() - 1], false);
    }
    let before = cs[idx - 1];
    let in_bin = cs[idx] - before;
    if in_bin == 0.0 {
        return (edges[idx], false);
    }
    let frac = (target - before) / in_bin;
    // The edge difference is taken in the edges' dtype, then promoted.
    let width = p.r(edges[idx + 1] - edges[idx]);
    (edges[idx] + frac * width, true)
}

/// `aggregate_feature_stats` over episodes.
pub fn aggregate(eps: &[FeatureStats]) -> Option<FeatureStats> {
    let first = eps.first()?;
    let d = first.mean.len();
    let total: u64 = eps.iter().map(|e| e.count).sum();
    let t = total as f64;
    let mean: Vec<f64> = (0..d)
        .map(|j| eps.iter().map(|e| e.mean[j] * e.count as f64).sum::<f64>() / t)
        .collect();
    let std = (0..d)
        .map(|j| {
            let v: f64 = eps
                .iter()
                .map(|e| {
                    let var = e.precision.r(e.std[j] * e.std[j]);
                    (var + (e.mean[j] - mean[j]).powi(2)) * e.count as f64
                })
                .sum();
            (v / t).sqrt()
        })
        .collect();
    let quantiles = (0..LEROBOT_QUANTILES.len())
        .map(|q| {
            (0..d)
                .map(|j| {
                    eps.iter()
                        .map(|e| e.quantiles[q][j] * e.count as f64)
                        .sum::<f64>()
                        / t
                })
                .collect()
        })
        .collect();
    Some(FeatureStats {
        min: (0..d)
            .map(|j| eps.iter().map(|e| e.min[j]).fold(f64::INFINITY, f64::min))
            .collect(),
        max: (0..d)
            .map(|j| {
                eps.iter()
                    .map(|e| e.max[j])
                    .fold(f64::NEG_INFINITY, f64::max)
            })
            .collect(),
        mean,
        std,
        count: total,
        quantiles,
        precision: Precision::F64,
        quantile_precision: vec![Precision::F64; LEROBOT_QUANTILES.len()],
    })
}

/// LeRobot's running aggregate: `stats = aggregate_stats([stats, episode_stats])` after each
/// saved episode (`LeRobotDatasetMetadata.save_episode`), so rounding follows that order.
pub fn aggregate_incremental(eps: &[FeatureStats]) -> Option<FeatureStats> {
    let mut it = eps.iter();
    let mut acc = it.next()?.clone();
    for e in it {
        acc = aggregate(&[acc, e.clone()])?;
    }
    Some(acc)
}

impl FeatureStats {
    /// Camera stats come out of LeRobot divided by 255 (in float32 for min/max/mean/std).
    pub fn scaled_for_image(mut self) -> Self {
        let p = self.precision;
        let f32div = |v: &mut Vec<f64>| v.iter_mut().for_each(|x| *x = p.r(*x / 255.0));
        f32div(&mut self.min);
        f32div(&mut self.max);
        f32div(&mut self.mean);
        f32div(&mut self.std);
        for (q, qp) in self.quantiles.iter_mut().zip(&self.quantile_precision) {
            q.iter_mut().for_each(|x| *x = qp.r(*x / 255.0));
        }
        self
    }

    /// `stats.json` entry; cameras nest every component as `[[v]]` (shape (C, 1, 1)).
    pub fn to_json(&self, image: bool) -> Value {
        let arr = |v: &[f64]| -> Value {
            if image {
                Value::Array(v.iter().map(|x| json!([[x]])).collect())
            } else {
                json!(v)
            }
        };
        let mut m = serde_json::Map::new();
        m.insert("min".into(), arr(&self.min));
        m.insert("max".into(), arr(&self.max));
        m.insert("mean".into(), arr(&self.mean));
        m.insert("std".into(), arr(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (q, (name, _)) in self.quantiles.iter().zip(LEROBOT_QUANTILES) {
            m.insert(name.into(), arr(q));
        }
        Value::Object(m)
    }
}

/// LeRobot's `sample_indices`: the frames of an episode its image stats look at.
pub fn lerobot_sample_indices(len: usize) -> Vec<usize> {
    // estimate_num_samples(min 100, max 10 000, power 0.75)
    let min = 100.min(len);
    let num = min.max(((len as f64).powf(0.75) as usize).min(10_000));
    if num <= 1 {
        return vec![0; num];
    }
    let last = (len - 1) as f64;
    let step = last / (num - 1) as f64;
    (0..num)
        .map(|i| if i == num - 1 { last } else { i as f64 * step })
        .map(|x| x.round_ties_even() as usize)
        .collect()
}

/// `auto_downsample_height_width`: the stride LeRobot subsamples large frames with.
pub fn lerobot_downsample_stride(height: usize, width: usize) -> usize {
    if height.max(width) < 300 {
        1
    } else if width > height {
        (width / 150).max(1)
    } else {
        (height / 150).max(1)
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

/// Progress callback: (done, total).
pub type Progress<'a> = &'a mut dyn FnMut(usize, usize);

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

/// LeRobot's `meta/stats.json` recomputed from the data: per-episode statistics of every
/// non-text feature (cameras from the frames LeRobot samples, scaled to [0, 1]), aggregated as
/// LeRobot aggregates them. For video cameras the frames are the decoded video, whereas LeRobot
/// computed its stats from the frames before encoding, so those differ by the codec's error.
pub fn lerobot_stats(
    ds: &LeRobotDataset,
    progress: Progress,
) -> Result<BTreeMap<String, FeatureStats>> {
    let mut per_key: BTreeMap<String, Vec<FeatureStats>> = BTreeMap::new();
    let n_eps = ds.episodes.len();
    for (done, ep) in ds.episodes.iter().enumerate() {
        let rows = ep.from as usize..ep.to as usize;
        let n = rows.len();
        for (key, f) in &ds.info.features {
            let st = match &f.kind {
                FeatureKind::Text => continue,
                FeatureKind::Image | FeatureKind::Video => {
                    let picks: Vec<i64> = lerobot_sample_indices(n)
                        .into_iter()
                        .map(|i| ep.from + i as i64)
                        .collect();
                    let frames = ds.camera_frames(key, ep, &picks, DEFAULT_TOLERANCE_S)?;
                    let mut px = Vec::new();
                    let mut c = 3;
                    for img in &frames {
                        let stride = lerobot_downsample_stride(img.height, img.width);
                        c = img.channels;
                        for y in (0..img.height).step_by(stride) {
                            for x in (0..img.width).step_by(stride) {
                                let o = (y * img.width + x) * c;
                                px.extend(img.data[o..o + c].iter().map(|&v| v as f64));
                            }
                        }
                    }
                    episode_feature_stats(&px, c, frames.len() as u64, Precision::F32)
                        .scaled_for_image()
                }
                FeatureKind::Numeric(dtype) => {
                    let (d, vals, p): (usize, Vec<f64>, Precision) = match key.as_str() {
                        // LeRobot records `frame_index / fps` as a Python float (float64) and
                        // computes its stats from that; the parquet holds it rounded to float32.
                        "timestamp" => (
                            1,
                            rows.clone()
                                .map(|r| {
                                    let t = ds.frame_index[r] as f64 / ds.fps();
                                    if t as f32 == ds.timestamp[r] {
                                        t
                                    } else {
                                        ds.timestamp[r] as f64
                                    }
                                })
                                .collect(),
                            Precision::F64,
                        ),
                        "index" => (
                            1,
                            ds.index[rows.clone()].iter().map(|&v| v as f64).collect(),
                            Precision::F64,
                        ),
                        "episode_index" => (
                            1,
                            ds.episode_index[rows.clone()]
                                .iter()
                                .map(|&v| v as f64)
                                .collect(),
                            Precision::F64,
                        ),
                        "frame_index" => (
                            1,
                            ds.frame_index[rows.clone()]
                                .iter()
                                .map(|&v| v as f64)
                                .collect(),
                            Precision::F64,
                        ),
                        "task_index" => (
                            1,
                            ds.task_index[rows.clone()]
                                .iter()
                                .map(|&v| v as f64)
                                .collect(),
                            Precision::F64,
                        ),
                        _ => {
                            let (d, v) = &ds.vectors[key];
                            let p = if dtype.starts_with("float32") || dtype == "float16" {
                                Precision::F32
                            } else {
                                Precision::F64
                            };
                            (
                                *d,
                                v[rows.start * d..rows.end * d]
                                    .iter()
                                    .map(|&x| x as f64)
                                    .collect(),
                                p,
                            )
                        }
                    };
                    episode_feature_stats(&vals, d, n as u64, p)
                }
            };
            per_key.entry(key.clone()).or_default().push(st);
        }
        progress(done + 1, n_eps);
    }
    Ok(per_key
        .into_iter()
        .filter_map(|(k, v)| aggregate_incremental(&v).map(|s| (k, s)))
        .collect())
}

/// `meta/stats.json` text for `lerobot_stats`' result.
pub fn lerobot_stats_json(ds: &LeRobotDataset, stats: &BTreeMap<String, FeatureStats>) -> Value {
    let m: serde_json::Map<String, Value> = stats
        .iter()
        .map(|(k, s)| {
            (
                k.clone(),
                s.to_json(ds.info.features.get(k).is_some_and(|f| f.is_visual())),
            )
        })
        .collect();
    Value::Object(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_numpy_endpoints() {
        let e = linspace_f32(0.0, 1.0, 5);
        assert_eq!(e, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        assert_eq!(linspace_f32(2.0, 2.0, 3), vec![2.0, 2.0, 2.0]);
    }

    #[test]
    fn histogram_bins_are_half_open_with_closed_last_bin() {
        let e = [0.0f32, 1.0, 2.0];
        assert_eq!(bin_of(&e, 0.0), Some(0));
        assert_eq!(bin_of(&e, 1.0), Some(1));
        assert_eq!(bin_of(&e, 2.0), Some(1));
        assert_eq!(bin_of(&e, 2.5), None);
        // Equal edges (a constant feature): numpy puts every value in the last bin.
        assert_eq!(bin_of(&[3.0, 3.0, 3.0], 3.0), Some(1));
    }

    #[test]
    fn openpi_stats_of_a_known_set() {
        // Values from openpi's RunningStats (normalize.py @ 15a9616) on the same two batches.
        // The second batch widens the range and forces a re-bin onto linspace(min, max), which
        // drops the old first bin (its left edge min - 1e-10 falls outside): hence q01[0].
        let mut s = OpenpiRunningStats::default();
        s.update(&[0.0, 10.0, 1.0, 11.0], 2).unwrap();
        s.update(&[2.0, 12.0, 3.0, 13.0], 2).unwrap();
        let r = s.finish().unwrap();
        assert_eq!(r.mean, vec![1.5, 11.5]);
        assert_eq!(r.std, vec![1.1180340051651, 1.1180340051651]);
        assert_eq!(r.q01, vec![0.9996000528335571, 10.0]);
        assert_eq!(r.q99, vec![3.0, 12.99940013885498]);
        assert!(OpenpiRunningStats::default().finish().is_err());
    }

    #[test]
    fn aggregate_weights_by_count() {
        let a = episode_feature_stats(&[0.0, 2.0], 1, 2, Precision::F64);
        let b = episode_feature_stats(&[4.0, 6.0, 8.0, 10.0], 1, 4, Precision::F64);
        let g = aggregate(&[a, b]).unwrap();
        assert_eq!(g.count, 6);
        assert!((g.mean[0] - 5.0).abs() < 1e-12);
        let var = [0.0f64, 2.0, 4.0, 6.0, 8.0, 10.0]
            .iter()
            .map(|x| (x - 5.0).powi(2))
            .sum::<f64>()
            / 6.0;
        assert!((g.std[0] - var.sqrt()).abs() < 1e-6);
        assert_eq!((g.min[0], g.max[0]), (0.0, 10.0));
    }

    #[test]
    fn sample_indices_like_lerobot() {
        assert_eq!(lerobot_sample_indices(5), vec![0, 1, 2, 3, 4]);
        let s = lerobot_sample_indices(1000);
        assert_eq!(s.len(), 177);
        assert_eq!((s[0], s[176]), (0, 999));
    }
}
