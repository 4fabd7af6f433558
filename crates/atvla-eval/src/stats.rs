//! Paired statistics for rows evaluated on the same seeds: the exact McNemar test on the
//! discordant pairs, a bootstrap interval of the paired difference in success, and the AUROC of
//! a score against a binary label (`U_t` against "refinement helped").

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Two rows compared episode by episode on the same seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    pub episodes: usize,
    /// Episodes where only `a` succeeded / only `b` succeeded.
    pub only_a: usize,
    pub only_b: usize,
    /// `rate(a) − rate(b)`.
    pub difference: f64,
    /// 95 % percentile-bootstrap interval of the difference (episodes resampled in pairs).
    pub difference_ci95: (f64, f64),
    /// Two-sided exact McNemar p-value (binomial test of `only_a` among the discordant pairs).
    pub p_value: f64,
}

/// `a` against `b`, success by success on the same episodes; `None` when the lengths differ or
/// there is nothing to compare.
pub fn paired(a: &[bool], b: &[bool], resamples: usize, seed: u64) -> Option<Paired> {
    if a.len() != b.len() || a.is_empty() {
        return None;
    }
    let n = a.len();
    let only_a = a.iter().zip(b).filter(|(&x, &y)| x && !y).count();
    let only_b = a.iter().zip(b).filter(|(&x, &y)| !x && y).count();
    let d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| f64::from(u8::from(x)) - f64::from(u8::from(y)))
        .collect();
    Some(Paired {
        episodes: n,
        only_a,
        only_b,
        difference: d.iter().sum::<f64>() / n as f64,
        difference_ci95: bootstrap_mean_ci(&d, resamples, seed),
        p_value: mcnemar_exact(only_a, only_b),
    })
}

/// Two-sided exact McNemar p-value for `b` and `c` discordant pairs: twice the smaller binomial
/// tail of Bin(b + c, ½), capped at 1 (McNemar 1947; the exact form of e.g. Fagerland et al.
/// 2013). Computed in log space so large counts do not overflow.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    let ln_half_n = n as f64 * 0.5f64.ln();
    let mut ln_choose = 0.0; // ln C(n, 0)
    let mut tail = 0.0;
    for i in 0..=k {
        if i > 0 {
            ln_choose += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// 95 % percentile-bootstrap interval of the mean of `x` (deterministic for a seed).
pub fn bootstrap_mean_ci(x: &[f64], resamples: usize, seed: u64) -> (f64, f64) {
    if x.is_empty() || resamples == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let n = x.len();
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| x[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (resamples - 1) as f64).round() as usize).min(resamples - 1)];
    (at(0.025), at(0.975))
}

/// The area under the ROC curve of `score` for `label` (the probability that a random positive
/// scores above a random negative, ties counting half); `None` without both classes.
pub fn auroc(score: &[f64], label: &[bool]) -> Option<f64> {
    let mut v: Vec<(f64, bool)> = score.iter().copied().zip(label.iter().copied()).collect();
    let pos = v.iter().filter(|(_, l)| *l).count();
    let neg = v.len() - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Mann–Whitney U from mid-ranks.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1].0 == v[i].0 {
            j += 1;
        }
        let mid = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += mid * v[i..=j].iter().filter(|(_, l)| *l).count() as f64;
        i = j + 1;
    }
    let u = rank_sum - (pos * (pos + 1)) as f64 / 2.0;
    Some(u / (pos * neg) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mcnemar_matches_the_binomial_by_brute_force() {
        // 2·P(X ≤ 2), X ~ Bin(12, ½) = 2·(1 + 12 + 66)/4096.
        assert!((mcnemar_exact(10, 2) - 2.0 * 79.0 / 4096.0).abs() < 1e-12);
        assert!((mcnemar_exact(2, 10) - mcnemar_exact(10, 2)).abs() < 1e-15);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        // Large counts stay finite: against a float64 sum of the exact terms.
        let (b, c) = (300usize, 250usize);
        let n = b + c;
        let mut tail = 0.0f64;
        let mut ln_c = 0.0f64;
        for i in 0..=c {
            if i > 0 {
                ln_c += ((n - i + 1) as f64).ln() - (i as f64).ln();
            }
            tail += (ln_c - n as f64 * std::f64::consts::LN_2).exp();
        }
        let p = mcnemar_exact(b, c);
        assert!((p - 2.0 * tail).abs() < 1e-12 && p > 0.01 && p < 0.1, "{p}");
    }

    #[test]
    fn paired_counts_discordant_pairs_and_brackets_the_difference() {
        let a: Vec<bool> = (0..200).map(|i| i % 2 == 0 || i % 5 == 0).collect();
        let b: Vec<bool> = (0..200).map(|i| i % 2 == 0).collect();
        let p = paired(&a, &b, 2000, 1).unwrap();
        assert_eq!((p.only_a, p.only_b), (20, 0));
        assert!((p.difference - 0.1).abs() < 1e-12);
        assert!(p.difference_ci95.0 > 0.0 && p.difference_ci95.0 < 0.1);
        assert!(p.difference_ci95.1 > 0.1 && p.difference_ci95.1 < 0.2);
        assert!(p.p_value < 1e-5);
        assert_eq!(paired(&a, &b, 2000, 1), Some(p));
        assert!(paired(&a[..3], &b, 10, 1).is_none());
    }

    #[test]
    fn auroc_of_known_orderings() {
        let s = [0.1, 0.2, 0.3, 0.4];
        assert_eq!(auroc(&s, &[false, false, true, true]), Some(1.0));
        assert_eq!(auroc(&s, &[true, true, false, false]), Some(0.0));
        assert_eq!(auroc(&[1.0, 1.0], &[true, false]), Some(0.5));
        // One inversion among 2 × 2 pairs.
        assert_eq!(auroc(&s, &[false, true, false, true]), Some(0.75));
        assert_eq!(auroc(&s, &[true; 4]), None);
    }
}
