//! The crop curriculum of stage 2 (eq. crop-curriculum) as pure functions: what the crop branch
//! sees in a phase ([`CropInput`]), the ramps of α and `p_drop` over its progress
//! ([`CropCurriculum`]), and where one sample's crop comes from ([`crop_source`], drawn by
//! [`CropSampler`]).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// What the crop branch sees during a phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CropInput {
    /// Base view only, crop branch off (stage 0).
    None,
    /// Every sample with the crop of its annotated region, no dropout (stage 1).
    GroundTruth,
    /// eq. crop-curriculum: ground truth → attention rollout with probability α, crop dropout
    /// with probability `p_drop` (stage 2).
    Curriculum(CropCurriculum),
}

/// The schedule of α and `p_drop` over a phase's progress: both 0 until `ramp_start`, linear
/// to `alpha_max` / `p_drop_max` at `ramp_end`, then constant (paper: 40 %, 90 %, 1, 0.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropCurriculum {
    pub ramp_start: f64,
    pub ramp_end: f64,
    pub alpha_max: f64,
    pub p_drop_max: f64,
}

/// `p` as a percentage without the float noise of `0.4 × 100 = 40.00000000000001`.
pub(crate) fn percent(p: f64) -> f64 {
    (p * 100.0 * 1e9).round() / 1e9
}

/// The ramp shared by α and `p_drop`: 0 before `start`, 1 from `end`, linear between.
pub fn ramp(progress: f64, start: f64, end: f64) -> f64 {
    ((progress - start) / (end - start)).clamp(0.0, 1.0)
}

impl CropCurriculum {
    /// The paper's stage-2 curriculum (Appendix, "Stable alignment", "Mixed transition",
    /// "Inference-alignment" phases).
    pub fn paper() -> Self {
        Self {
            ramp_start: 0.4,
            ramp_end: 0.9,
            alpha_max: 1.0,
            p_drop_max: 0.3,
        }
    }

    /// α at `progress` ∈ [0, 1] of the phase: the probability that a non-dropped sample's crop
    /// comes from attention rollout rather than the annotation.
    pub fn alpha(&self, progress: f64) -> f64 {
        self.alpha_max * ramp(progress, self.ramp_start, self.ramp_end)
    }

    /// `p_drop` at `progress`: the probability that a sample loses its whole crop segment.
    pub fn p_drop(&self, progress: f64) -> f64 {
        self.p_drop_max * ramp(progress, self.ramp_start, self.ramp_end)
    }

    /// Every value in [0, 1] and `ramp_start < ramp_end`; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in [
            ("ramp_start", self.ramp_start),
            ("ramp_end", self.ramp_end),
            ("alpha_max", self.alpha_max),
            ("p_drop_max", self.p_drop_max),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} must lie in [0, 1], got {v}"));
            }
        }
        if self.ramp_start >= self.ramp_end {
            return Err(format!(
                "ramp_start ({}) must be < ramp_end ({})",
                self.ramp_start, self.ramp_end
            ));
        }
        Ok(())
    }

    /// The progress points worth showing: start, ramp start, ramp middle, ramp end, end
    /// (the paper's 0, 40, 65, 90, 100 %).
    pub fn milestones(&self) -> [f64; 5] {
        [
            0.0,
            self.ramp_start,
            0.5 * (self.ramp_start + self.ramp_end),
            self.ramp_end,
            1.0,
        ]
    }
}

impl CropInput {
    /// `(α, p_drop)` at `progress`, or `None` when the crop branch is off.
    pub fn probabilities(&self, progress: f64) -> Option<(f64, f64)> {
        match self {
            CropInput::None => None,
            CropInput::GroundTruth => Some((0.0, 0.0)),
            CropInput::Curriculum(c) => Some((c.alpha(progress), c.p_drop(progress))),
        }
    }

    /// Whether any sample of the phase carries a crop.
    pub fn uses_crops(&self) -> bool {
        !matches!(self, CropInput::None)
    }

    pub(crate) fn describe(&self) -> String {
        match self {
            CropInput::None => "none (base view only)".into(),
            CropInput::GroundTruth => "ground truth, no dropout".into(),
            CropInput::Curriculum(c) => format!(
                "curriculum: α 0→{} and p_drop 0→{} over {}–{} %",
                c.alpha_max,
                c.p_drop_max,
                percent(c.ramp_start),
                percent(c.ramp_end)
            ),
        }
    }
}

/// Where one sample's crop comes from (eq. crop-curriculum).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CropSource {
    /// Crop dropout: the whole crop-view segment is removed (base-only input).
    Dropped,
    /// `b^gt`: the annotated region.
    GroundTruth,
    /// `b^roll`: the model's own attention rollout, which was valid.
    Rollout,
    /// `∅`: rollout was chosen but invalid, so the sample is base-only; never a ground-truth
    /// fallback, as at deployment.
    BaseOnlyInvalidRollout,
}

/// eq. crop-curriculum for one sample: dropped when `u_drop < p_drop`; otherwise rollout when
/// `u < α` and the rollout is valid, base-only when `u < α` and it is not, ground truth when
/// `u ≥ α`. `u_drop`, `u` ~ U(0, 1).
pub fn crop_source(
    u_drop: f64,
    u: f64,
    alpha: f64,
    p_drop: f64,
    rollout_valid: bool,
) -> CropSource {
    if u_drop < p_drop {
        CropSource::Dropped
    } else if u >= alpha {
        CropSource::GroundTruth
    } else if rollout_valid {
        CropSource::Rollout
    } else {
        CropSource::BaseOnlyInvalidRollout
    }
}

/// Draws [`crop_source`] from a seeded generator: two uniforms per sample whatever the
/// outcome, so the stream of later samples does not depend on earlier rollouts' validity.
pub struct CropSampler {
    rng: StdRng,
}

impl CropSampler {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// One sample's source. `rollout_valid` is asked only when the rollout would be used
    /// (not dropped and `u < α`), so a caller computes the rollout only then.
    pub fn draw(
        &mut self,
        alpha: f64,
        p_drop: f64,
        rollout_valid: impl FnOnce() -> bool,
    ) -> CropSource {
        let u_drop: f64 = self.rng.random();
        let u: f64 = self.rng.random();
        let needs_rollout = u_drop >= p_drop && u < alpha;
        crop_source(u_drop, u, alpha, p_drop, needs_rollout && rollout_valid())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: [f64; 5] = [0.0, 0.4, 0.65, 0.9, 1.0];

    #[test]
    fn alpha_and_p_drop_at_the_papers_milestones() {
        let c = CropCurriculum::paper();
        let alpha: Vec<f64> = P.iter().map(|&p| c.alpha(p)).collect();
        let p_drop: Vec<f64> = P.iter().map(|&p| c.p_drop(p)).collect();
        assert_eq!(alpha, [0.0, 0.0, 0.5, 1.0, 1.0]);
        assert_eq!(p_drop, [0.0, 0.0, 0.15, 0.3, 0.3]);
        assert_eq!(c.milestones(), P);
        // Flat before the ramp and after it, linear inside it.
        assert_eq!(c.alpha(0.2), 0.0);
        assert_eq!(c.alpha(0.95), 1.0);
        assert!((c.alpha(0.5) - 0.2).abs() < 1e-15);
        assert!((c.p_drop(0.8) - 0.24).abs() < 1e-15);
        for i in 1..=1000 {
            let (a, b) = ((i - 1) as f64 / 1000.0, i as f64 / 1000.0);
            assert!(c.alpha(b) >= c.alpha(a) && c.p_drop(b) >= c.p_drop(a));
        }
    }

    #[test]
    fn crop_input_probabilities() {
        assert_eq!(CropInput::None.probabilities(0.5), None);
        assert_eq!(CropInput::GroundTruth.probabilities(0.99), Some((0.0, 0.0)));
        let c = CropInput::Curriculum(CropCurriculum::paper());
        assert_eq!(c.probabilities(0.65), Some((0.5, 0.15)));
        assert!(!CropInput::None.uses_crops() && c.uses_crops());
    }

    #[test]
    fn crop_source_follows_eq_crop_curriculum() {
        use CropSource::*;
        // Dropout comes first, whatever u and validity.
        assert_eq!(crop_source(0.1, 0.0, 1.0, 0.3, true), Dropped);
        assert_eq!(crop_source(0.29, 0.9, 0.0, 0.3, false), Dropped);
        // Not dropped: u < α → rollout if valid, else base-only; u ≥ α → ground truth.
        assert_eq!(crop_source(0.3, 0.2, 0.5, 0.3, true), Rollout);
        assert_eq!(
            crop_source(0.3, 0.2, 0.5, 0.3, false),
            BaseOnlyInvalidRollout
        );
        assert_eq!(crop_source(0.3, 0.5, 0.5, 0.3, true), GroundTruth);
        assert_eq!(crop_source(0.3, 0.5, 0.5, 0.3, false), GroundTruth);
        // Stable-alignment phase (α = p_drop = 0): always ground truth.
        assert_eq!(crop_source(0.0, 0.0, 0.0, 0.0, false), GroundTruth);
        // Inference-alignment phase (α = 1): never ground truth for a non-dropped sample.
        for v in [true, false] {
            assert_ne!(crop_source(0.99, 0.999_999, 1.0, 0.3, v), GroundTruth);
        }
    }

    /// Over N = 200 000 draws each source's count is Binomial(N, q) with q from the analytic
    /// probabilities P(Dropped) = p, P(Rollout) = (1−p)·α·v, P(∅) = (1−p)·α·(1−v),
    /// P(GT) = (1−p)·(1−α) (v: the rollout validity rate). Each count must lie within
    /// 5 standard deviations, 5·√(N·q·(1−q)) ≤ 5·√(200 000 / 4) ≈ 1 118 draws (0.56 % of N); a
    /// correct sampler fails one such check with probability ≈ 6e-7.
    #[test]
    fn sampled_sources_match_the_analytic_probabilities() {
        use CropSource::*;
        const N: u64 = 200_000;
        let settings = [
            (0.0, 0.0, 0.7),
            (0.5, 0.15, 0.7),
            (1.0, 0.3, 0.7),
            (0.3, 0.1, 0.0),
            (0.8, 0.25, 1.0),
            (1.0, 0.3, 0.5),
        ];
        for (i, &(alpha, p_drop, valid_rate)) in settings.iter().enumerate() {
            let mut sampler = CropSampler::new(100 + i as u64);
            let mut validity = StdRng::seed_from_u64(900 + i as u64);
            let mut counts = std::collections::BTreeMap::<CropSource, u64>::new();
            let mut asked = 0u64;
            for _ in 0..N {
                let mut invalid_drawn = false;
                let s = sampler.draw(alpha, p_drop, || {
                    asked += 1;
                    let v = validity.random::<f64>() < valid_rate;
                    invalid_drawn = !v;
                    v
                });
                // An invalid rollout never falls back to ground truth.
                if invalid_drawn {
                    assert_eq!(s, BaseOnlyInvalidRollout);
                }
                assert!(s != GroundTruth || !invalid_drawn);
                *counts.entry(s).or_default() += 1;
            }
            let expected = [
                (Dropped, p_drop),
                (Rollout, (1.0 - p_drop) * alpha * valid_rate),
                (
                    BaseOnlyInvalidRollout,
                    (1.0 - p_drop) * alpha * (1.0 - valid_rate),
                ),
                (GroundTruth, (1.0 - p_drop) * (1.0 - alpha)),
            ];
            let total: f64 = expected.iter().map(|(_, q)| q).sum();
            assert!((total - 1.0).abs() < 1e-12);
            for (src, q) in expected {
                let n = counts.get(&src).copied().unwrap_or(0) as f64;
                let mean = N as f64 * q;
                let bound = 5.0 * (N as f64 * q * (1.0 - q)).sqrt();
                assert!(
                    (n - mean).abs() <= bound,
                    "α {alpha}, p_drop {p_drop}, v {valid_rate}: {src:?} {n} vs {mean} ± {bound}"
                );
                if q == 0.0 {
                    assert_eq!(n, 0.0, "{src:?} impossible at α {alpha}, p_drop {p_drop}");
                }
            }
            // Validity is asked exactly for the samples that would use the rollout.
            let used = counts.get(&Rollout).copied().unwrap_or(0)
                + counts.get(&BaseOnlyInvalidRollout).copied().unwrap_or(0);
            assert_eq!(asked, used);
        }
    }

    #[test]
    fn sampler_is_reproducible_from_its_seed() {
        let draws = |seed| {
            let mut s = CropSampler::new(seed);
            (0..64)
                .map(|i| s.draw(0.5, 0.2, || i % 3 != 0))
                .collect::<Vec<_>>()
        };
        assert_eq!(draws(7), draws(7));
        assert_ne!(draws(7), draws(8));
    }
}
