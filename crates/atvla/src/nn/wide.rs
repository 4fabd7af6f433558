//! Element-wise kernels compiled for AVX2 where the CPU has it.
//!
//! The crate builds for the baseline x86-64 target (SSE2: four f32 lanes), so a vectorised loop
//! runs at half the width of any AVX2 CPU. [`wide`] runs a closure inside a function compiled
//! with AVX2 enabled, chosen at run time; when LLVM inlines the closure (small ones, whose
//! bodies are `#[inline(always)]`), its loops are vectorised eight lanes wide. It does not
//! always: a closure left out of line shows up under its own name in `perf` and runs at the
//! baseline width, so larger kernels name an AVX2 function of their own
//! (`onepass::softmax_chunk_wide`). Rust never contracts `a * b + c` into a fused
//! multiply-add, so both builds compute the same bits: only the speed depends on the CPU.

/// `f()`, compiled with AVX2 when the CPU has it.
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above), the one feature `avx2` enables.
        return unsafe { avx2(f) };
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Lanes of the multi-accumulator reductions below: a sum or max over eight interleaved
/// partial results, so the loop is not one chain of dependent additions (and vectorises).
pub(crate) const LANES: usize = 8;

/// `max(x)` (the first element for an empty remainder; `x` non-empty).
#[inline(always)]
pub(crate) fn max_f32(x: &[f32]) -> f32 {
    let mut m = [x[0]; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (mi, &v) in m.iter_mut().zip(c) {
            *mi = if v > *mi { v } else { *mi };
        }
    }
    let mut out = m
        .iter()
        .copied()
        .fold(x[0], |a, b| if b > a { b } else { a });
    for &v in rest {
        out = if v > out { v } else { out };
    }
    out
}

/// `Σ x`, eight interleaved partial sums added pairwise, then the remainder.
#[inline(always)]
pub(crate) fn sum_f32(x: &[f32]) -> f32 {
    let mut s = [0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (si, &v) in s.iter_mut().zip(c) {
            *si += v;
        }
    }
    lanes_total(s) + rest.iter().copied().sum::<f32>()
}

/// `Σ a ⊙ b`, as [`sum_f32`] sums.
#[inline(always)]
pub(crate) fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut s = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((si, &u), &v) in s.iter_mut().zip(x).zip(y) {
            *si += u * v;
        }
    }
    lanes_total(s) + ra.iter().zip(rb).map(|(&u, &v)| u * v).sum::<f32>()
}

#[inline(always)]
fn lanes_total(s: [f32; LANES]) -> f32 {
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.37)
            .collect()
    }

    /// Every length around the lane count, against f64 references: the max exactly, sums to
    /// f32 rounding.
    #[test]
    fn reductions_match_references() {
        for n in 1..40 {
            let x = data(n);
            let y: Vec<f32> = x.iter().map(|v| v * 0.5 + 1.0).collect();
            let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(max_f32(&x), m, "n {n}");
            let s: f64 = x.iter().map(|&v| v as f64).sum();
            let d: f64 = x.iter().zip(&y).map(|(&u, &v)| u as f64 * v as f64).sum();
            let scale: f64 = x.iter().map(|&v| (v as f64).abs()).sum::<f64>().max(1.0);
            assert!((sum_f32(&x) as f64 - s).abs() <= 1e-6 * scale, "n {n}");
            let dscale: f64 = x
                .iter()
                .zip(&y)
                .map(|(&u, &v)| (u as f64 * v as f64).abs())
                .sum();
            assert!(
                (dot_f32(&x, &y) as f64 - d).abs() <= 1e-6 * dscale.max(1.0),
                "n {n}"
            );
        }
    }

    /// The AVX2 build and the baseline build of one computation give the same bits.
    #[test]
    fn the_wide_build_computes_the_same_bits() {
        let x = data(1000);
        let y: Vec<f32> = x.iter().map(|v| v.sin()).collect();
        let plain = (sum_f32(&x), dot_f32(&x, &y), max_f32(&x));
        let w = wide(|| (sum_f32(&x), dot_f32(&x, &y), max_f32(&x)));
        assert_eq!(plain.0.to_bits(), w.0.to_bits());
        assert_eq!(plain.1.to_bits(), w.1.to_bits());
        assert_eq!(plain.2.to_bits(), w.2.to_bits());
    }
}
