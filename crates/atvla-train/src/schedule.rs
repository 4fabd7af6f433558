//! Learning-rate schedules as pure functions of the optimiser step.

/// A learning-rate schedule: the rate at optimiser step `step` (0 for the first update).
#[derive(Debug, Clone, PartialEq)]
pub enum Schedule {
    /// The same rate at every step (the paper's stage-2 AdamW at 1e-4).
    Constant { lr: f64 },
    /// Linear warm-up, then cosine decay to `decay_lr`, as LeRobot's
    /// `CosineDecayWithWarmupSchedulerConfig` (`lerobot/optim/schedulers.py`), which PI0's
    /// presets use: peak 2.5e-5, 1 000 warm-up steps, 30 000 decay steps, down to 2.5e-6.
    WarmupCosine {
        peak_lr: f64,
        decay_lr: f64,
        warmup_steps: u64,
        decay_steps: u64,
    },
}

impl Schedule {
    /// LeRobot PI0's default scheduler preset.
    pub fn lerobot_pi0() -> Self {
        Schedule::WarmupCosine {
            peak_lr: 2.5e-5,
            decay_lr: 2.5e-6,
            warmup_steps: 1_000,
            decay_steps: 30_000,
        }
    }

    /// The rate at `step`.
    pub fn lr(&self, step: u64) -> f64 {
        match *self {
            Schedule::Constant { lr } => lr,
            Schedule::WarmupCosine {
                peak_lr,
                decay_lr,
                warmup_steps,
                decay_steps,
            } => peak_lr * warmup_cosine_factor(step, peak_lr, decay_lr, warmup_steps, decay_steps),
        }
    }
}

/// The multiplier of the peak rate in LeRobot's `lr_lambda`: during warm-up a line from
/// `1/(W+1)` at step 0 to 1 at step `W`; after it `(1−α)·½(1+cos(π·min(s, D)/D)) + α` with
/// `α = decay_lr/peak_lr`, evaluated at the global step `s` (LeRobot does not shift the
/// cosine by the warm-up).
pub fn warmup_cosine_factor(
    step: u64,
    peak_lr: f64,
    decay_lr: f64,
    warmup_steps: u64,
    decay_steps: u64,
) -> f64 {
    if step < warmup_steps {
        let w = warmup_steps as f64;
        if step == 0 {
            return 1.0 / (w + 1.0);
        }
        let frac = 1.0 - step as f64 / w;
        return (1.0 / (w + 1.0) - 1.0) * frac + 1.0;
    }
    let d = decay_steps.max(1) as f64;
    let s = (step as f64).min(d);
    let cosine = 0.5 * (1.0 + (std::f64::consts::PI * s / d).cos());
    let alpha = decay_lr / peak_lr;
    (1.0 - alpha) * cosine + alpha
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_is_constant() {
        let s = Schedule::Constant { lr: 1e-4 };
        assert_eq!(s.lr(0), 1e-4);
        assert_eq!(s.lr(70_000), 1e-4);
    }

    #[test]
    fn warmup_cosine_landmarks() {
        let s = Schedule::lerobot_pi0();
        // Step 0: peak/(W+1); warm-up is linear and reaches the peak at W.
        assert!((s.lr(0) - 2.5e-5 / 1001.0).abs() < 1e-18);
        let mid = s.lr(500);
        let expect = 2.5e-5 * ((1.0 / 1001.0 - 1.0) * 0.5 + 1.0);
        assert!((mid - expect).abs() < 1e-18, "{mid} vs {expect}");
        // At W the cosine of step W/D (not 0): slightly below the peak.
        let at_w = s.lr(1_000);
        let c = 0.5 * (1.0 + (std::f64::consts::PI * 1000.0 / 30000.0).cos());
        assert!((at_w - 2.5e-5 * (0.9 * c + 0.1)).abs() < 1e-18);
        assert!(at_w < 2.5e-5 && at_w > 2.4e-5);
        // Half-way through the decay: the mean of peak and floor; after D: the floor.
        assert!((s.lr(15_000) - (2.5e-5 + 2.5e-6) / 2.0).abs() < 1e-15);
        assert!((s.lr(30_000) - 2.5e-6).abs() < 1e-18);
        assert!((s.lr(90_000) - 2.5e-6).abs() < 1e-18);
    }

    #[test]
    fn warmup_is_monotone_and_decay_is_monotone() {
        let s = Schedule::lerobot_pi0();
        for t in 1..1_000 {
            assert!(s.lr(t) > s.lr(t - 1));
        }
        for t in 1_001..30_000 {
            assert!(s.lr(t) <= s.lr(t - 1));
        }
    }
}
