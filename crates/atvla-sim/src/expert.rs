//! A scripted expert for the tabletop task. It reads the scene (privileged: it knows where the
//! button is) but does not fly at the answer: it first comes to hover over the red plate's
//! centre, stops there for one step, then makes its final move to the button, aligns, descends
//! and presses. Its demonstrations are imperfect the way teleoperation is: every translational
//! command carries Gaussian noise.
//!
//! Why the stop: an expert that flies straight at the button arrives already aligned on most
//! frames it hovers on, which teaches a policy that cannot see the button "descend wherever you
//! arrive", confidently, and its sampled chunks then agree exactly where they should not. With
//! the stop, every demonstration passes through the same frame — hovering over the plate's
//! centre — from which the next action depends on where the button is: the ambiguity a blind
//! policy shows as disagreement among its K samples (`U_t`, eq. uncertainty).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::env::{Env, Start, ACTION_DIM, MAX_STEPS, XY_STEP, Z_CONTACT, Z_STEP};
use crate::render::Effector;
use crate::scene::{Scene, MAIN_SIZE};
use crate::SimError;

/// The expert's behaviour; [`ExpertConfig::default`] is the one demonstrations are recorded with.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Standard deviation of the noise added to each normalised Δx, Δy, Δz command.
    pub noise_std: f64,
    /// Height the approach flies at before the final descent (world units).
    pub hover_z: f64,
    /// Horizontal error (px at 448) below which the expert counts as over its goal.
    pub align_px: f64,
    /// Steps it holds still over the plate's centre before moving to the button.
    pub pause_steps: usize,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            noise_std: 0.05,
            hover_z: 0.09,
            align_px: 1.5,
            pause_steps: 1,
        }
    }
}

/// Where the expert is in its plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Flying to hover over the plate's centre (vector-clipped, descending to hover height).
    Approach,
    /// Holding still over the plate's centre; the count is the steps held so far.
    Pause(usize),
    /// Moving to the button and pressing it.
    Press,
}

pub struct Expert {
    cfg: ExpertConfig,
    rng: StdRng,
    phase: Phase,
}

/// A standard normal sample (Box–Muller), so the noise needs nothing beyond `rand`.
fn gaussian(rng: &mut StdRng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The normalised move towards `goal` from `e`, clipped as a vector so the direction is kept.
fn towards(goal: [f64; 2], e: &Effector) -> ([f64; 2], f64) {
    let err = [goal[0] - e.pos[0], goal[1] - e.pos[1]];
    let dist_px = err[0].hypot(err[1]) * MAIN_SIZE as f64;
    let xy = [err[0] / XY_STEP, err[1] / XY_STEP];
    let big = xy[0].abs().max(xy[1].abs());
    let xy = if big > 1.0 {
        [xy[0] / big, xy[1] / big]
    } else {
        xy
    };
    (xy, dist_px)
}

impl Expert {
    /// The expert of episode `seed`, noise drawn from its own stream.
    pub fn new(seed: u64, cfg: ExpertConfig) -> Self {
        Self {
            cfg,
            rng: StdRng::seed_from_u64(seed ^ 0x5eed_e4be_47c0_ffee),
            phase: Phase::Approach,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The next action `[Δx, Δy, Δz, gripper]` for the effector `e` in `scene`.
    pub fn act(&mut self, scene: &Scene, e: &Effector) -> [f32; ACTION_DIM] {
        let at_hover = e.pos[2] <= self.cfg.hover_z + 0.01;
        let hover_dz = ((self.cfg.hover_z - e.pos[2]) / Z_STEP).clamp(-1.0, 1.0);
        if self.phase == Phase::Approach {
            let (_, d) = towards(scene.target().centre, e);
            if d <= self.cfg.align_px && at_hover {
                self.phase = Phase::Pause(0);
            }
        }
        if let Phase::Pause(n) = self.phase {
            if n >= self.cfg.pause_steps {
                self.phase = Phase::Press;
            }
        }
        let (xy, z, close) = match self.phase {
            Phase::Approach => (towards(scene.target().centre, e).0, hover_dz, false),
            Phase::Pause(n) => {
                self.phase = Phase::Pause(n + 1);
                ([0.0, 0.0], hover_dz, false)
            }
            Phase::Press => {
                let (xy, d) = towards(scene.detail_point(), e);
                if d <= self.cfg.align_px && at_hover {
                    // Close on the step that reaches contact height.
                    (xy, -1.0, e.pos[2] - Z_STEP <= Z_CONTACT)
                } else if e.closed {
                    // A closed gripper that fell short of contact keeps going down.
                    (xy, -1.0, true)
                } else {
                    (xy, hover_dz, false)
                }
            }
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
    rollout_from(seed, Start::Anywhere, cfg)
}

/// [`rollout`] with the effector starting as `start` says.
pub fn rollout_from(
    seed: u64,
    start: Start,
    cfg: &ExpertConfig,
) -> Result<(bool, usize), SimError> {
    let mut env = Env::with_start(seed, start);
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
    use crate::env::detail_distance_px;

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
        let mean = steps.iter().sum::<usize>() as f64 / n as f64;
        eprintln!(
            "expert success {ok}/{n} = {rate:.3}, steps {}..={} (mean {mean:.1})",
            steps.iter().min().unwrap(),
            steps.iter().max().unwrap()
        );
        assert!(rate >= 0.95, "expert success {rate}");
    }

    /// The over-target start leaves only the pause, the final move and the press, and the
    /// expert still does them.
    #[test]
    fn the_expert_succeeds_from_over_the_target() {
        let cfg = ExpertConfig::default();
        let n = 400;
        let mut ok = 0;
        let mut steps = Vec::new();
        for seed in 0..n {
            let (s, t) = rollout_from(seed, Start::OverTarget, &cfg).unwrap();
            ok += s as usize;
            steps.push(t);
        }
        steps.sort_unstable();
        let median = steps[steps.len() / 2];
        eprintln!(
            "expert from over the target: {ok}/{n}, steps {}..={} (median {median})",
            steps[0],
            steps[steps.len() - 1]
        );
        assert!(ok as f64 / n as f64 >= 0.95, "{ok}/{n}");
        // Short enough that a 10-action chunk from most first frames holds the final move.
        assert!(median <= 6, "median {median} steps");
    }

    #[test]
    fn without_noise_the_expert_never_misses() {
        let cfg = ExpertConfig {
            noise_std: 0.0,
            ..ExpertConfig::default()
        };
        for seed in 0..100 {
            assert!(rollout(seed, &cfg).unwrap().0, "seed {seed}");
        }
    }

    /// Every episode passes through a hover over the plate's centre, holding still, before the
    /// final move: the frames whose next action depends on the button.
    #[test]
    fn the_expert_stops_over_the_plate_before_its_final_move() {
        for seed in 0..50 {
            let mut env = Env::new(seed);
            let mut expert = Expert::new(seed, ExpertConfig::default());
            let mut paused_at = None;
            loop {
                let before = expert.phase();
                let a = expert.act(env.scene(), env.effector());
                if matches!(expert.phase(), Phase::Pause(_)) && before != expert.phase() {
                    let c = env.scene().target().centre;
                    let e = env.effector().pos;
                    let d = (c[0] - e[0]).hypot(c[1] - e[1]) * MAIN_SIZE as f64;
                    assert!(d <= 1.5, "seed {seed}: pauses {d} px from the centre");
                    // Holding still: only the noise moves it.
                    assert!(a[0].abs() < 0.3 && a[1].abs() < 0.3);
                    paused_at.get_or_insert(env.steps());
                }
                let p = env.advance(a).unwrap();
                if p.done {
                    assert!(p.success, "seed {seed}");
                    assert!(detail_distance_px(env.scene(), env.effector()) <= 8.0);
                    break;
                }
            }
            assert!(paused_at.is_some(), "seed {seed}: never paused");
        }
    }
}
