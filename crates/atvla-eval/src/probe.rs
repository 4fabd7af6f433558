//! Linear probes of what a set of features holds: ridge regression fitted on one part of the
//! frames and scored (held-out R²) on the rest, λ chosen by cross-validation. The report asks
//! with them whether the vision tokens hold the plate's position and the button's offset, in the
//! base view and in the crop the refinement re-encodes.

/// Ridge regression `y ≈ X·w + b` fitted on rows `fit` (features standardised on them, λ on the
/// standardised weights, solved in float64 by Cholesky), scored on rows `score`: the R² of each
/// target column, averaged. With fewer fitting rows than features it solves the dual,
/// `w = Zᵀ(ZZᵀ + λI)⁻¹y` (the push-through identity: the same weights, an `n × n` system instead
/// of `d × d`), so a 1 024-dim probe on a few hundred frames costs what the frames do.
pub fn ridge_r2(
    x: &[Vec<f64>],
    y: &[[f64; 2]],
    fit: &[usize],
    score: &[usize],
    lambda: f64,
) -> f64 {
    ridge_r2_with(x, y, fit, score, lambda, fit.len() < x[0].len())
}

/// [`ridge_r2`] by the primal (`dual = false`) or the dual system.
fn ridge_r2_with(
    x: &[Vec<f64>],
    y: &[[f64; 2]],
    fit: &[usize],
    score: &[usize],
    lambda: f64,
    dual: bool,
) -> f64 {
    let d = x[0].len();
    let nf = fit.len() as f64;
    let mean: Vec<f64> = (0..d)
        .map(|j| fit.iter().map(|&i| x[i][j]).sum::<f64>() / nf)
        .collect();
    let sd: Vec<f64> = (0..d)
        .map(|j| {
            let v = fit
                .iter()
                .map(|&i| (x[i][j] - mean[j]).powi(2))
                .sum::<f64>()
                / nf;
            v.sqrt().max(1e-9)
        })
        .collect();
    let zs: Vec<Vec<f64>> = x
        .iter()
        .map(|r| (0..d).map(|j| (r[j] - mean[j]) / sd[j]).collect())
        .collect();
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(u, v)| u * v).sum::<f64>();
    // On centred features the intercept is the target's fitting mean. Primal: A = ZᵀZ + λI over
    // the d features; dual: A = ZZᵀ + λI over the fitting rows.
    let n = if dual { fit.len() } else { d };
    let mut a = vec![0.0; n * n];
    if dual {
        for (p, &i) in fit.iter().enumerate() {
            for (q, &j) in fit.iter().enumerate().take(p + 1) {
                a[p * n + q] = dot(&zs[i], &zs[j]);
            }
        }
    } else {
        for &i in fit {
            for p in 0..d {
                for q in 0..=p {
                    a[p * n + q] += zs[i][p] * zs[i][q];
                }
            }
        }
    }
    for p in 0..n {
        for q in 0..p {
            a[q * n + p] = a[p * n + q];
        }
        a[p * n + p] += lambda;
    }
    let l = cholesky(&a, n);
    let mut r2 = 0.0;
    for t in [0usize, 1].map(|c| y.iter().map(|r| r[c]).collect::<Vec<f64>>()) {
        let ym = fit.iter().map(|&i| t[i]).sum::<f64>() / nf;
        let w: Vec<f64> = if dual {
            let alpha = cholesky_solve(&l, n, fit.iter().map(|&i| t[i] - ym).collect());
            (0..d)
                .map(|p| fit.iter().zip(&alpha).map(|(&i, a)| zs[i][p] * a).sum())
                .collect()
        } else {
            let b = (0..d)
                .map(|p| fit.iter().map(|&i| zs[i][p] * (t[i] - ym)).sum())
                .collect();
            cholesky_solve(&l, n, b)
        };
        let pred = |i: usize| ym + dot(&zs[i], &w);
        let yt = score.iter().map(|&i| t[i]).sum::<f64>() / score.len() as f64;
        let ss_res: f64 = score.iter().map(|&i| (t[i] - pred(i)).powi(2)).sum();
        let ss_tot: f64 = score.iter().map(|&i| (t[i] - yt).powi(2)).sum();
        r2 += 1.0 - ss_res / ss_tot.max(1e-12);
    }
    r2 / 2.0
}

/// The lower Cholesky factor `L` of the symmetric positive definite `n × n` matrix `a`
/// (`A = LLᵀ`, row-major).
fn cholesky(a: &[f64], n: usize) -> Vec<f64> {
    let mut l = vec![0.0; n * n];
    for p in 0..n {
        for q in 0..=p {
            let s: f64 = (0..q).map(|k| l[p * n + k] * l[q * n + k]).sum();
            l[p * n + q] = if p == q {
                (a[p * n + p] - s).max(1e-12).sqrt()
            } else {
                (a[p * n + q] - s) / l[q * n + q]
            };
        }
    }
    l
}

/// `A⁻¹b` from `A`'s Cholesky factor `l`: forward then back substitution.
fn cholesky_solve(l: &[f64], n: usize, mut b: Vec<f64>) -> Vec<f64> {
    for p in 0..n {
        let s: f64 = (0..p).map(|k| l[p * n + k] * b[k]).sum();
        b[p] = (b[p] - s) / l[p * n + p];
    }
    for p in (0..n).rev() {
        let s: f64 = (p + 1..n).map(|k| l[k * n + p] * b[k]).sum();
        b[p] = (b[p] - s) / l[p * n + p];
    }
    b
}

/// The ridge probe's held-out R²: λ chosen from a grid by 5-fold cross-validation on the first
/// `train` rows, then fitted on all of them and scored on the rest.
pub fn probe_r2(x: &[Vec<f64>], y: &[[f64; 2]], train: usize) -> f64 {
    const LAMBDAS: [f64; 6] = [0.1, 1.0, 10.0, 100.0, 1_000.0, 10_000.0];
    let folds = 5;
    let cv = |lambda: f64| -> f64 {
        (0..folds)
            .map(|k| {
                let (val, fit): (Vec<usize>, Vec<usize>) = (0..train).partition(|i| i % folds == k);
                ridge_r2(x, y, &fit, &val, lambda)
            })
            .sum::<f64>()
            / folds as f64
    };
    let scores: Vec<(f64, f64)> = LAMBDAS.iter().map(|&l| (l, cv(l))).collect();
    let best = scores
        .iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(1.0, |s| s.0);
    let fit: Vec<usize> = (0..train).collect();
    let score: Vec<usize> = (train..x.len()).collect();
    ridge_r2(x, y, &fit, &score, best)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Uniform draws in [−0.5, 0.5) from a 64-bit LCG (no dependency, the same on every machine).
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut rng = seed;
        move || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        }
    }

    /// A noiseless linear target is recovered (R² ≈ 1), and a target independent of the features
    /// scores about 0 or below.
    #[test]
    fn the_probe_finds_a_linear_target_and_not_noise() {
        let mut next = uniform(12345);
        let x: Vec<Vec<f64>> = (0..200).map(|_| (0..8).map(|_| next()).collect()).collect();
        let y: Vec<[f64; 2]> = x
            .iter()
            .map(|r| [3.0 * r[0] - r[5] + 1.0, 0.5 * r[2]])
            .collect();
        assert!(probe_r2(&x, &y, 140) > 0.99);
        let noise: Vec<[f64; 2]> = (0..200).map(|_| [next(), next()]).collect();
        assert!(probe_r2(&x, &noise, 140) < 0.1);
    }

    /// The dual system gives the primal's fit (the push-through identity), with fewer rows than
    /// features and with more, at every λ of the grid.
    #[test]
    fn the_dual_ridge_is_the_primal_ridge() {
        let mut next = uniform(777);
        for (rows, dims) in [(30, 50), (60, 12)] {
            let x: Vec<Vec<f64>> = (0..rows)
                .map(|_| (0..dims).map(|_| next()).collect())
                .collect();
            let y: Vec<[f64; 2]> = x.iter().map(|r| [r[0] - 2.0 * r[3], r[1] + r[2]]).collect();
            let fit: Vec<usize> = (0..rows * 2 / 3).collect();
            let score: Vec<usize> = (rows * 2 / 3..rows).collect();
            for lambda in [0.1, 1.0, 10.0, 100.0] {
                let p = ridge_r2_with(&x, &y, &fit, &score, lambda, false);
                let d = ridge_r2_with(&x, &y, &fit, &score, lambda, true);
                assert!((p - d).abs() < 1e-9, "{rows}×{dims} λ {lambda}: {p} vs {d}");
            }
        }
    }
}
