//! A scripted expert for the tabletop task: it reads the scene (privileged: it knows where the
//! target's dot is), flies above the dot at hover height, aligns, descends and closes the gripper.
//! Its demonstrations are imperfect the way teleoperation is: every translational command carries
//! Gaussian noise, and some episodes overshoot the first approach and correct it.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::env::{Env, ACTION_DIM, MAX_STEPS, XY_STEP, Z_CONTACT, Z_STEP};
use crate::render::Effector;
use crate::scene::{Scene, MAIN_SIZE};
use crate::SimError;

/// The expert's behaviour; [`ExpertConfig::default`] is the one demonstrations are recorded with.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Standard deviation of the noise added to each normalised Δx, Δy, Δz command.
    pub noise_std: f64,
    /// Probability that an episode overshoots its first unclipped approach step.
    pub overshoot_prob: f64,
    /// Gain of that step (1 = no overshoot).
    pub overshoot_gain: f64,
    /// Height the approach flies at before the final descent (world units).
    pub hover_z: f64,
    /// Horizontal error (main px) below which the expert starts the descent.
    pub align_px: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            noise_std: 0.05,
            overshoot_prob: 0.2,
            overshoot_gain: 1.6,
            hover_z: 0.09,
            align_px: 1.5,
        }
    }
}

pub struct Expert {
    cfg: ExpertConfig,
    rng: StdRng,
    overshoot_pending: bool,
}

/// A standard normal sample (Box–Muller), so the noise needs nothing beyond `rand`.
fn gaussian(rng: &mut StdRng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl Expert {
    /// The expert of episode `seed`, noise drawn from its own stream.
    pub fn new(seed: u64, cfg: ExpertConfig) -> Self {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed_e4be_47c0_ffee);
        let overshoot_pending = rng.random_bool(cfg.overshoot_prob.clamp(0.0, 1.0));
        Self {
            cfg,
            rng,
            overshoot_pending,
        }
    }

    /// The next action `[Δx, Δy, Δz, gripper]` for the effector `e` in `scene`.
    pub fn act(&mut self, scene: &Scene, e: &Effector) -> [f32; ACTION_DIM] {
        let goal = scene.detail_point();
        let err = [goal[0] - e.pos[0], goal[1] - e.pos[1]];
        let dist_px = err[0].hypot(err[1]) * MAIN_SIZE as f64;
        let mut xy = [err[0] / XY_STEP, err[1] / XY_STEP];
        // Clip as a vector so the direction is kept.
        let big = xy[0].abs().max(xy[1].abs());
        if big > 1.0 {
            xy = [xy[0] / big, xy[1] / big];
        } else if self.overshoot_pending && dist_px > 3.0 * self.cfg.align_px {
            xy = xy.map(|v| (v * self.cfg.overshoot_gain).clamp(-1.0, 1.0));
            self.overshoot_pending = false;
        }
        let descend = dist_px <= self.cfg.align_px && e.pos[2] <= self.cfg.hover_z + 0.01;
        let (z, close) = if descend {
            // Close on the step that reaches contact height; until then keep descending.
            (-1.0, e.pos[2] - Z_STEP <= Z_CONTACT)
        } else if e.closed && e.pos[2] <= self.cfg.hover_z + 0.01 {
            // A closed gripper that fell short of contact keeps going down.
            (-1.0, true)
        } else {
            (
                ((self.cfg.hover_z - e.pos[2]) / Z_STEP).clamp(-1.0, 1.0),
                false,
            )
        };
        let mut a = [xy[0], xy[1], z];
        for v in &mut a {
            *v = (*v + self.cfg.noise_std * gaussian(&mut self.rng)).clamp(-1.0, 1.0);
        }
        [
            a[0] as f32,
            a[1] as f32,
            a[2] as f32,
            if close { 1.0 } else { -1.0 },
        ]
    }
}

/// Runs the expert on episode `seed` without rendering; returns whether it succeeded and the
/// number of steps.
pub fn rollout(seed: u64, cfg: &ExpertConfig) -> Result<(bool, usize), SimError> {
    let mut env = Env::new(seed);
    let mut expert = Expert::new(seed, cfg.clone());
    for _ in 0..MAX_STEPS {
        let a = expert.act(env.scene(), env.effector());
        let p = env.advance(a)?;
        if p.done {
            return Ok((p.success, p.steps));
        }
    }
    Ok((false, MAX_STEPS))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expert_succeeds_on_at_least_95_percent_of_seeds() {
        let cfg = ExpertConfig::default();
        let n = 400;
        let mut ok = 0;
        let mut steps = Vec::new();
        for seed in 0..n {
            let (s, t) = rollout(seed, &cfg).unwrap();
            ok += s as usize;
            steps.push(t);
        }
        let rate = ok as f64 / n as f64;
        eprintln!(
            "expert success {ok}/{n} = {rate:.3}, steps {}..={}",
            steps.iter().min().unwrap(),
            steps.iter().max().unwrap()
        );
        assert!(rate >= 0.95, "expert success {rate}");
    }

    #[test]
    fn without_noise_the_expert_never_misses() {
        let cfg = ExpertConfig {
            noise_std: 0.0,
            overshoot_prob: 0.0,
            ..ExpertConfig::default()
        };
        for seed in 0..100 {
            assert!(rollout(seed, &cfg).unwrap().0, "seed {seed}");
        }
    }

    #[test]
    fn overshoot_passes_the_goal_and_recovers() {
        let cfg = ExpertConfig {
            noise_std: 0.0,
            overshoot_prob: 1.0,
            ..ExpertConfig::default()
        };
        let seed = 7;
        let mut env = Env::new(seed);
        let mut expert = Expert::new(seed, cfg);
        let goal = env.scene().detail_point();
        let mut crossed = false;
        loop {
            let e = env.effector().pos;
            let a = expert.act(env.scene(), env.effector());
            let p = env.advance(a).unwrap();
            let n = env.effector().pos;
            // The error changes sign on some axis: the effector went past the goal.
            crossed |= (0..2).any(|i| (goal[i] - e[i]) * (goal[i] - n[i]) < -1e-12);
            if p.done {
                assert!(p.success);
                break;
            }
        }
        assert!(crossed);
    }
}
