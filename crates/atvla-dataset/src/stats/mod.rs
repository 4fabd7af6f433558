//! Normalisation statistics in the two conventions policies are trained with.
//!
//! * openpi (`src/openpi/shared/normalize.py::RunningStats`, driven by
//!   `scripts/compute_norm_stats.py`): one update per training sample, so every H-step action
//!   chunk is counted (each frame about H times, the repeated end-of-episode actions included);
//!   population std from running `E[x]` and `E[x²]`; q01/q99 read off 5000-bin histograms without
//!   interpolation.
//! * LeRobot (`src/lerobot/datasets/compute_stats.py` @ 0.6.1): per-frame statistics of each
//!   episode (`compute_episode_stats`, `RunningQuantileStats` with interpolated quantiles), then
//!   `aggregate_stats`: count-weighted means and quantiles, parallel-variance std.
//!
//! Arithmetic follows numpy's dtypes: float32 data gives float32 edges, means and std (NEP 50
//! keeps Python scalars weak), the aggregation and interpolated quantiles are float64.

mod lerobot;
mod openpi;

pub use lerobot::*;
pub use openpi::*;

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

/// Progress callback: (done, total).
pub type Progress<'a> = &'a mut dyn FnMut(usize, usize);

#[cfg(test)]
mod tests {
    use super::lerobot::*;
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

    /// A large feature's columns are computed on threads: each equals the same column alone
    /// (`d = 1`, one thread), bit for bit, quantile precisions included.
    #[test]
    fn threaded_columns_equal_each_column_alone() {
        let (n, d) = (30_000, 3);
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let rows: Vec<f64> = (0..n * d)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                f64::from((x % 256) as u32) / 255.0
            })
            .collect();
        assert!(rows.len() >= 1 << 16, "the threaded path runs");
        for p in [Precision::F32, Precision::F64] {
            let all = episode_feature_stats(&rows, d, n as u64, p);
            for j in 0..d {
                let col: Vec<f64> = rows.iter().skip(j).step_by(d).copied().collect();
                let one = episode_feature_stats(&col, 1, n as u64, p);
                assert_eq!(all.min[j], one.min[0]);
                assert_eq!(all.max[j], one.max[0]);
                assert_eq!(all.mean[j].to_bits(), one.mean[0].to_bits());
                assert_eq!(all.std[j].to_bits(), one.std[0].to_bits());
                for q in 0..all.quantiles.len() {
                    assert_eq!(all.quantiles[q][j].to_bits(), one.quantiles[q][0].to_bits());
                }
            }
        }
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
