//! Sample-disagreement uncertainty of the action expert (paper §"Uncertainty-Gated Action
//! Prediction", eq. `eq:uncertainty` / Appendix eq. `eq:uncertainty-app`).
//!
//! The action expert draws `K` chunks `A^(k)_{1:H}` from independent noise under one shared prefix
//! KV cache. The gate compares `U_t` (the mean, over the first `h` executed steps and the
//! translational dims, of the per-entry sample standard deviation) with a calibrated threshold `τ`
//! (see [`crate::policy::calibrate`]); when `U_t ≤ τ` the mean chunk ([`mean_chunk`]) is executed.
//!
//! Layout: the `K` chunks are one row-major buffer of shape `[K, H, A]` (chunk, step, action dim),
//! i.e. entry `(k, j, d)` lives at `(k * H + j) * A + d`. Everything is accumulated in `f64`: the
//! spread between samples can be orders of magnitude below the action values, and the two-pass
//! (mean, then squared deviations) form avoids the cancellation of `E[x²] − E[x]²`.

use thiserror::Error;

/// Translational dims `D_tr = {Δx, Δy, Δz}` of the LIBERO / pi0 action vector (first three
/// entries of the un-normalised 7-D end-effector delta action).
pub const DEFAULT_TRANSLATIONAL_DIMS: [usize; 3] = [0, 1, 2];

/// Shape of a stack of `K` sampled action chunks, `[K, H, A]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkShape {
    /// Number of sampled chunks `K`.
    pub samples: usize,
    /// Chunk horizon `H` (50 for pi0).
    pub horizon: usize,
    /// Action dimension `A` (e.g. 7 for LIBERO after un-padding, 32 padded).
    pub action_dim: usize,
}

impl ChunkShape {
    /// Number of `f32` values a buffer of this shape holds.
    pub fn len(&self) -> usize {
        self.samples * self.horizon * self.action_dim
    }

    /// True when the shape holds no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why `U_t` or the mean chunk could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum UncertaintyError {
    /// The sample standard deviation (the `1/(K−1)` form of eq. `eq:uncertainty`) needs `K ≥ 2`.
    #[error("need at least 2 sampled action chunks for a sample std, got K = {0}")]
    TooFewSamples(usize),
    /// A chunk has no steps or no action dims.
    #[error("empty action chunk (H = {horizon}, A = {action_dim})")]
    EmptyChunk { horizon: usize, action_dim: usize },
    /// `h` must satisfy `1 ≤ h ≤ H`.
    #[error("executed horizon h = {h} must satisfy 1 <= h <= H = {horizon}")]
    BadHorizon { h: usize, horizon: usize },
    /// `D_tr` is empty.
    #[error("the set of translational dims is empty")]
    NoDims,
    /// A dim index in `D_tr` is `≥ A`.
    #[error("translational dim {dim} is out of range for action dim {action_dim}")]
    DimOutOfRange { dim: usize, action_dim: usize },
    /// A dim appears twice in `D_tr`; it would be double-weighted in the mean.
    #[error("translational dim {0} is listed twice")]
    DuplicateDim(usize),
    /// The buffer length does not match `K·H·A`.
    #[error("buffer holds {len} values but K*H*A = {expected}")]
    ShapeMismatch { len: usize, expected: usize },
    /// A sampled action is NaN or infinite.
    #[error("non-finite action value at chunk {chunk}, step {step}, dim {dim}")]
    NonFinite {
        chunk: usize,
        step: usize,
        dim: usize,
    },
}

/// Validates the buffer against `shape` and rejects non-finite values anywhere in it.
///
/// The whole buffer is checked (not only the `h × D_tr` block that enters `U_t`): a non-finite
/// value in any chunk would also poison the mean chunk that the confident path executes, so a
/// broken sample must never be silently gated as "confident".
fn check_chunks(chunks: &[f32], shape: ChunkShape) -> Result<(), UncertaintyError> {
    if shape.samples < 2 {
        return Err(UncertaintyError::TooFewSamples(shape.samples));
    }
    if shape.horizon == 0 || shape.action_dim == 0 {
        return Err(UncertaintyError::EmptyChunk {
            horizon: shape.horizon,
            action_dim: shape.action_dim,
        });
    }
    if chunks.len() != shape.len() {
        return Err(UncertaintyError::ShapeMismatch {
            len: chunks.len(),
            expected: shape.len(),
        });
    }
    if let Some(i) = chunks.iter().position(|v| !v.is_finite()) {
        let per_chunk = shape.horizon * shape.action_dim;
        return Err(UncertaintyError::NonFinite {
            chunk: i / per_chunk,
            step: (i % per_chunk) / shape.action_dim,
            dim: i % shape.action_dim,
        });
    }
    Ok(())
}

/// Action uncertainty `U_t`, eq. `eq:uncertainty` (= Appendix eq. `eq:uncertainty-app`):
///
/// `U_t = 1/(h |D_tr|) Σ_{j=1..h} Σ_{d∈D_tr} sqrt( 1/(K−1) Σ_k (A^(k)_{j,d} − Ā_{j,d})² )`,
/// with `Ā_{j,d} = 1/K Σ_k A^(k)_{j,d}`.
///
/// `chunks` is `[K, H, A]` row-major (see the module docs), `h` the number of actions executed
/// before the next policy query (`1 ≤ h ≤ H`), `translational_dims` the set `D_tr` (normally
/// [`DEFAULT_TRANSLATIONAL_DIMS`]). Only rows `0..h` and the dims in `D_tr` enter the value,
/// but the whole buffer must be finite (see [`UncertaintyError::NonFinite`]). Computed in `f64`.
pub fn uncertainty(
    chunks: &[f32],
    shape: ChunkShape,
    h: usize,
    translational_dims: &[usize],
) -> Result<f64, UncertaintyError> {
    check_chunks(chunks, shape)?;
    if h == 0 || h > shape.horizon {
        return Err(UncertaintyError::BadHorizon {
            h,
            horizon: shape.horizon,
        });
    }
    if translational_dims.is_empty() {
        return Err(UncertaintyError::NoDims);
    }
    for (i, &d) in translational_dims.iter().enumerate() {
        if d >= shape.action_dim {
            return Err(UncertaintyError::DimOutOfRange {
                dim: d,
                action_dim: shape.action_dim,
            });
        }
        if translational_dims[..i].contains(&d) {
            return Err(UncertaintyError::DuplicateDim(d));
        }
    }

    let k = shape.samples;
    let at = |chunk: usize, step: usize, dim: usize| -> f64 {
        f64::from(chunks[(chunk * shape.horizon + step) * shape.action_dim + dim])
    };
    let mut total = 0.0f64;
    for j in 0..h {
        for &d in translational_dims {
            let mean = (0..k).map(|c| at(c, j, d)).sum::<f64>() / k as f64;
            let ss = (0..k)
                .map(|c| {
                    let e = at(c, j, d) - mean;
                    e * e
                })
                .sum::<f64>();
            total += (ss / (k - 1) as f64).sqrt();
        }
    }
    Ok(total / (h * translational_dims.len()) as f64)
}

/// The mean action chunk `Ā_{1:H}` (the `Ā_{j,d}` of eq. `eq:uncertainty-app`), returned as
/// `[H, A]` row-major. This is what the confident path (`U_t ≤ τ`) executes. Accumulated in
/// `f64`, rounded once to `f32`.
pub fn mean_chunk(chunks: &[f32], shape: ChunkShape) -> Result<Vec<f32>, UncertaintyError> {
    check_chunks(chunks, shape)?;
    let per_chunk = shape.horizon * shape.action_dim;
    let mut acc = vec![0.0f64; per_chunk];
    for chunk in chunks.chunks_exact(per_chunk) {
        for (a, &v) in acc.iter_mut().zip(chunk) {
            *a += f64::from(v);
        }
    }
    let k = shape.samples as f64;
    Ok(acc.into_iter().map(|s| (s / k) as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn shape(samples: usize, horizon: usize, action_dim: usize) -> ChunkShape {
        ChunkShape {
            samples,
            horizon,
            action_dim,
        }
    }

    fn random_chunks(rng: &mut impl Rng, s: ChunkShape) -> Vec<f32> {
        (0..s.len()).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn hand_computed_example() {
        // K = 3, H = 2, A = 4, h = 1, D_tr = {0, 1, 2}.
        // Step 0 values per dim across the 3 chunks:
        //   dim 0: 1, 2, 3   mean 2, squared devs 1+0+1 = 2, /(K-1)=1, sqrt = 1
        //   dim 1: 0, 0, 6   mean 2, devs 4+4+16 = 24, /2 = 12, sqrt = 2*sqrt(3)
        //   dim 2: 5, 5, 5   mean 5, devs 0, sqrt = 0
        //   dim 3: 0, 100, -100  (not in D_tr)
        // U = (1 + 2*sqrt(3) + 0) / (1 * 3) = (1 + 3.4641016151377544) / 3 = 1.4880338717125848
        // Step 1 is ignored because h = 1 (filled with large values).
        #[rustfmt::skip]
        let chunks = [
            1.0, 0.0, 5.0, 0.0,     50.0, -50.0, 7.0, 1.0,
            2.0, 0.0, 5.0, 100.0,   -9.0, 30.0, 1.0, 1.0,
            3.0, 6.0, 5.0, -100.0,  20.0, 8.0, -3.0, 1.0,
        ];
        let u = uncertainty(&chunks, shape(3, 2, 4), 1, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        let expected = (1.0 + 2.0 * 3.0f64.sqrt()) / 3.0;
        assert!((u - expected).abs() < 1e-12, "{u} vs {expected}");
        assert!((u - 1.4880338717125848).abs() < 1e-12);
    }

    #[test]
    fn k2_closed_form() {
        // For K = 2 the sample std of {a, b} is |a - b| / sqrt(2).
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let s = shape(2, 10, 7);
        let chunks = random_chunks(&mut rng, s);
        let h = 4;
        let mut expected = 0.0f64;
        for j in 0..h {
            for d in 0..3 {
                let a = f64::from(chunks[j * 7 + d]);
                let b = f64::from(chunks[(10 + j) * 7 + d]);
                expected += (a - b).abs() / 2.0f64.sqrt();
            }
        }
        expected /= (h * 3) as f64;
        let u = uncertainty(&chunks, s, h, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert!((u - expected).abs() < 1e-12, "{u} vs {expected}");
    }

    #[test]
    fn identical_samples_give_zero() {
        let row: Vec<f32> = (0..5 * 7).map(|i| i as f32 * 0.37).collect();
        let chunks: Vec<f32> = row.iter().chain(&row).chain(&row).copied().collect();
        let u = uncertainty(&chunks, shape(3, 5, 7), 5, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert_eq!(u, 0.0);
    }

    #[test]
    fn invariant_to_adding_a_constant() {
        // Shift every sample by the same constant (per entry or globally): std is unchanged.
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let s = shape(4, 50, 7);
        let chunks = random_chunks(&mut rng, s);
        let u0 = uncertainty(&chunks, s, 5, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        // Global constant (exact in f32 for values in [-1, 1] plus 0.5 ... up to rounding).
        let shifted: Vec<f32> = chunks.iter().map(|v| v + 0.5).collect();
        let u1 = uncertainty(&shifted, s, 5, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert!((u0 - u1).abs() < 1e-6, "{u0} vs {u1}");
        // Per-(j, d) offset shared by all chunks: a power of two keeps f32 arithmetic exact.
        let per_entry: Vec<f32> = chunks
            .iter()
            .enumerate()
            .map(|(i, v)| v + ((i % (50 * 7)) as f32 % 5.0) * 2.0)
            .collect();
        let u2 = uncertainty(&per_entry, s, 5, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert!((u0 - u2).abs() < 1e-6, "{u0} vs {u2}");
    }

    #[test]
    fn scales_linearly() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let s = shape(4, 8, 7);
        let chunks = random_chunks(&mut rng, s);
        let u0 = uncertainty(&chunks, s, 8, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        let doubled: Vec<f32> = chunks.iter().map(|v| v * 2.0).collect();
        let u1 = uncertainty(&doubled, s, 8, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert!((2.0 * u0 - u1).abs() < 1e-12);
    }

    #[test]
    fn only_first_h_rows_and_translational_dims_matter() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let s = shape(4, 50, 7);
        let chunks = random_chunks(&mut rng, s);
        let h = 5;
        let u0 = uncertainty(&chunks, s, h, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        let mut other = chunks.clone();
        for k in 0..4 {
            for j in 0..50 {
                for d in 0..7 {
                    if j >= h || d >= 3 {
                        other[(k * 50 + j) * 7 + d] = rng.random_range(-100.0..100.0);
                    }
                }
            }
        }
        let u1 = uncertainty(&other, s, h, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert_eq!(u0, u1);
        // Changing a used entry does change U.
        other[2] += 10.0;
        let u2 = uncertainty(&other, s, h, &DEFAULT_TRANSLATIONAL_DIMS).unwrap();
        assert!(u2 > u0);
    }

    #[test]
    fn custom_dims_and_order_independence() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let s = shape(5, 6, 7);
        let chunks = random_chunks(&mut rng, s);
        let a = uncertainty(&chunks, s, 6, &[4, 1]).unwrap();
        let b = uncertainty(&chunks, s, 6, &[1, 4]).unwrap();
        assert!((a - b).abs() < 1e-15);
        // Mean over dims of the single-dim values.
        let a4 = uncertainty(&chunks, s, 6, &[4]).unwrap();
        let a1 = uncertainty(&chunks, s, 6, &[1]).unwrap();
        assert!((a - 0.5 * (a1 + a4)).abs() < 1e-12);
    }

    #[test]
    fn errors() {
        let s = shape(3, 4, 7);
        let ok = vec![0.0f32; s.len()];
        let d = &DEFAULT_TRANSLATIONAL_DIMS;
        assert_eq!(
            uncertainty(&ok[..28], shape(1, 4, 7), 1, d),
            Err(UncertaintyError::TooFewSamples(1))
        );
        assert_eq!(
            uncertainty(&[], shape(0, 4, 7), 1, d),
            Err(UncertaintyError::TooFewSamples(0))
        );
        assert_eq!(
            uncertainty(&ok, s, 0, d),
            Err(UncertaintyError::BadHorizon { h: 0, horizon: 4 })
        );
        assert_eq!(
            uncertainty(&ok, s, 5, d),
            Err(UncertaintyError::BadHorizon { h: 5, horizon: 4 })
        );
        assert_eq!(
            uncertainty(&ok, s, 1, &[0, 7]),
            Err(UncertaintyError::DimOutOfRange {
                dim: 7,
                action_dim: 7
            })
        );
        assert_eq!(
            uncertainty(&ok, s, 1, &[0, 0]),
            Err(UncertaintyError::DuplicateDim(0))
        );
        assert_eq!(uncertainty(&ok, s, 1, &[]), Err(UncertaintyError::NoDims));
        assert_eq!(
            uncertainty(&ok[1..], s, 1, d),
            Err(UncertaintyError::ShapeMismatch {
                len: 83,
                expected: 84
            })
        );
        assert_eq!(
            uncertainty(&[], shape(2, 0, 7), 1, d),
            Err(UncertaintyError::EmptyChunk {
                horizon: 0,
                action_dim: 7
            })
        );
        let mut bad = ok.clone();
        bad[(2 * 4 + 3) * 7 + 5] = f32::NAN; // chunk 2, step 3, dim 5
        assert_eq!(
            uncertainty(&bad, s, 1, d),
            Err(UncertaintyError::NonFinite {
                chunk: 2,
                step: 3,
                dim: 5
            })
        );
        bad[(2 * 4 + 3) * 7 + 5] = f32::INFINITY;
        assert!(matches!(
            mean_chunk(&bad, s),
            Err(UncertaintyError::NonFinite { .. })
        ));
        assert!(matches!(
            mean_chunk(&ok, shape(1, 4, 7)),
            Err(UncertaintyError::TooFewSamples(1))
        ));
    }

    #[test]
    fn mean_chunk_values() {
        // K = 2, H = 1, A = 3: mean of [1, 2, 3] and [3, 6, -3] = [2, 4, 0].
        let m = mean_chunk(&[1.0, 2.0, 3.0, 3.0, 6.0, -3.0], shape(2, 1, 3)).unwrap();
        assert_eq!(m, vec![2.0, 4.0, 0.0]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let s = shape(4, 50, 32);
        let chunks = random_chunks(&mut rng, s);
        let m = mean_chunk(&chunks, s).unwrap();
        assert_eq!(m.len(), 50 * 32);
        for i in [0usize, 17, 50 * 32 - 1] {
            let e: f64 = (0..4)
                .map(|k| f64::from(chunks[k * 50 * 32 + i]))
                .sum::<f64>()
                / 4.0;
            assert!((f64::from(m[i]) - e).abs() < 1e-7);
        }
    }
}
