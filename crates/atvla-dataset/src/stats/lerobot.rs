//! LeRobot's convention: per-episode `RunningQuantileStats`, then `aggregate_stats`
//! (`src/lerobot/datasets/compute_stats.py` @ 0.6.1).

use std::collections::BTreeMap;

use serde_json::{json, Value};

use crate::chunk::DEFAULT_TOLERANCE_S;
use crate::dataset::LeRobotDataset;
use crate::error::Result;
use crate::info::FeatureKind;

use super::*;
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
pub(super) fn linspace_p(p: Precision, start: f64, stop: f64, n: usize) -> Vec<f64> {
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

pub(super) fn bin_of_f64(edges: &[f64], x: f64) -> Option<usize> {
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
    if n < 2 {
        // `_compute_basic_stats`: numpy std, quantiles equal to the mean.
        let cols: Vec<Vec<f64>> = (0..d).map(|j| column(rows, d, j)).collect();
        let (min, max) = cols.iter().map(|c| min_max(c)).unzip();
        let mean: Vec<f64> = cols.iter().map(|c| mean_of(c, false, p)).collect();
        let std = cols
            .iter()
            .zip(&mean)
            .map(|(c, m)| p.r((c.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64).sqrt()))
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
    // Columns are independent: each is computed whole on its own thread when the feature is
    // large (an image's channels: most of `demo record` ran here on one core), in the same order
    // of operations as one thread, so every value is the same.
    let big = d > 1 && rows.len() >= 1 << 16;
    let cols: Vec<ColumnStats> = if big {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..d)
                .map(|j| s.spawn(move || column_stats(&column(rows, d, j), p)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    } else {
        (0..d)
            .map(|j| column_stats(&column(rows, d, j), p))
            .collect()
    };
    let mut quantiles = vec![Vec::with_capacity(d); LEROBOT_QUANTILES.len()];
    let mut quantile_precision = vec![p; LEROBOT_QUANTILES.len()];
    for c in &cols {
        for (qi, &(v, interpolated)) in c.quantiles.iter().enumerate() {
            if interpolated {
                quantile_precision[qi] = Precision::F64;
            }
            quantiles[qi].push(v);
        }
    }
    FeatureStats {
        min: cols.iter().map(|c| c.min).collect(),
        max: cols.iter().map(|c| c.max).collect(),
        mean: cols.iter().map(|c| c.mean).collect(),
        std: cols.iter().map(|c| c.std).collect(),
        count,
        quantiles,
        precision: p,
        quantile_precision,
    }
}

/// Column `j` of row-major `[n, d]` rows, gathered once (the same values in the same order as a
/// strided walk, so every sum below is unchanged).
fn column(rows: &[f64], d: usize, j: usize) -> Vec<f64> {
    rows.iter().skip(j).step_by(d).copied().collect()
}

fn min_max(c: &[f64]) -> (f64, f64) {
    (
        c.iter().copied().fold(f64::INFINITY, f64::min),
        c.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    )
}

/// Axis-0 mean (of squares when `sq`), accumulated row after row in the working dtype.
fn mean_of(c: &[f64], sq: bool, p: Precision) -> f64 {
    p.r(c
        .iter()
        .fold(0.0, |a, &x| p.r(a + if sq { p.r(x * x) } else { x }))
        / c.len() as f64)
}

/// One column's statistics for `n ≥ 2` rows; quantiles with whether each was interpolated.
struct ColumnStats {
    min: f64,
    max: f64,
    mean: f64,
    std: f64,
    quantiles: Vec<(f64, bool)>,
}

fn column_stats(c: &[f64], p: Precision) -> ColumnStats {
    let n = c.len();
    let (min, max) = min_max(c);
    let mean = mean_of(c, false, p);
    let msq = mean_of(c, true, p);
    let std = p.r(p.r(msq - p.r(mean * mean)).max(0.0).sqrt());
    let edges = linspace_p(p, p.r(min - 1e-10), p.r(max + 1e-10), BINS + 1);
    let mut h = vec![0.0; BINS];
    for &x in c {
        if let Some(b) = bin_of_f64(&edges, x) {
            h[b] += 1.0;
        }
    }
    let cs = cumsum(&h);
    let quantiles = LEROBOT_QUANTILES
        .iter()
        .map(|(_, q)| interpolated_quantile(&cs, &edges, q * n as f64, p))
        .collect();
    ColumnStats {
        min,
        max,
        mean,
        std,
        quantiles,
    }
}

/// `RunningQuantileStats._compute_single_quantile`: linear inside the bin.
/// Returns the value and whether it was interpolated (a float64) rather than an edge.
pub(super) fn interpolated_quantile(
    cs: &[f64],
    edges: &[f64],
    target: f64,
    p: Precision,
) -> (f64, bool) {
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
                    let c = atvla_types::CHANNELS;
                    for img in &frames {
                        let stride = lerobot_downsample_stride(img.height, img.width);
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
