//! The tabletop task as a closed loop: `reset(seed)` → [`SimFrame`], `step(action)` →
//! [`StepResult`]. An action is `[Δx, Δy, Δz, gripper]` in normalised units: each translation is
//! clipped to [−1, 1] and scaled by [`XY_STEP`] / [`Z_STEP`] (world units per step); the gripper is
//! closed while `gripper > 0`. The episode ends at the first step that leaves the effector at or
//! below [`Z_CONTACT`] with the gripper closed (a press: success iff it is within
//! [`SUCCESS_RADIUS_PX`] camera pixels of the red plate's button), or after [`MAX_STEPS`] steps.

use atvla_types::{PixelBox, RgbImage};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::render::{render_main, Effector};
use crate::scene::{Scene, MAIN_SIZE, PLATE_RADIUS_PX, SUCCESS_RADIUS_PX};
use crate::SimError;

/// Largest horizontal move per step and axis (world units; 26.9 main px).
pub const XY_STEP: f64 = 0.06;
/// Largest vertical move per step (world units).
pub const Z_STEP: f64 = 0.06;
/// Heights at or below this are contact with the table.
pub const Z_CONTACT: f64 = 0.04;
/// Highest the effector goes.
pub const Z_MAX: f64 = 1.0;
/// Episode limit, in steps.
pub const MAX_STEPS: usize = 60;
/// Start heights are drawn from this range; start x, y from `[0.1, 0.9]`.
pub const START_Z: std::ops::Range<f64> = 0.5..0.8;
/// [`Start::OverTarget`]: start heights (one or two descents above the expert's hover height).
pub const OVER_TARGET_Z: std::ops::Range<f64> = 0.09..0.21;
/// [`Start::OverTarget`]: the start is uniform in a disc of this radius (px at 448) around the
/// red plate's centre (inside the plate, so coarse localisation is already done).
pub const OVER_TARGET_RADIUS_PX: f64 = 40.0;

/// Where an episode's effector starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Start {
    /// Anywhere over the table, high up: the task as the demo defines it (find the plate, then
    /// press its button).
    #[default]
    Anywhere,
    /// Just above the red plate, near its centre: the precision part alone (every chunk of a
    /// demonstration holds the button-dependent final move). A diagnostic of whether a policy
    /// reads the button, not the demo's task.
    OverTarget,
}

impl Start {
    pub const NAMES: [&'static str; 2] = ["anywhere", "over-target"];

    pub fn name(self) -> &'static str {
        match self {
            Self::Anywhere => "anywhere",
            Self::OverTarget => "over-target",
        }
    }
}

impl std::fmt::Display for Start {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Start {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "anywhere" => Ok(Self::Anywhere),
            "over-target" => Ok(Self::OverTarget),
            other => Err(format!(
                "unknown start {other:?} (expected one of {})",
                Self::NAMES.join(", ")
            )),
        }
    }
}
/// Dimensions of `observation.state` (`x, y, z, gripper`) and of the action.
pub const STATE_DIM: usize = 4;
pub const ACTION_DIM: usize = 4;

/// What the policy sees, and what the recorder and evaluator read.
#[derive(Debug, Clone, PartialEq)]
pub struct SimFrame {
    /// The camera, 448×448 RGB u8 HWC.
    pub image: RgbImage,
    /// `[x, y, z, gripper]`: position in world units, gripper 1 closed / 0 open.
    pub state: [f32; STATE_DIM],
    /// b^gt of this frame in camera pixels `[x0, y0, x1, y1]` (the smallest window's square
    /// around the red plate, `Scene::task_box`).
    pub task_box: PixelBox,
    /// The red plate's tight bounding box (for reporting).
    pub tight_box: PixelBox,
}

#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    pub obs: SimFrame,
    pub done: bool,
    pub success: bool,
}

/// Episode progress after an action, without rendering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    pub done: bool,
    pub success: bool,
    /// Steps taken so far.
    pub steps: usize,
}

pub struct Env {
    start: Start,
    scene: Scene,
    effector: Effector,
    steps: usize,
    done: bool,
    success: bool,
}

impl Env {
    /// A fresh episode of `seed` (the layout and the effector's start), starting anywhere.
    pub fn new(seed: u64) -> Self {
        Self::with_start(seed, Start::Anywhere)
    }

    /// A fresh episode of `seed` whose effector starts as `start` says (the same layout).
    pub fn with_start(seed: u64, start: Start) -> Self {
        let scene = Scene::generate(seed);
        // A separate stream so the start does not shift when the layout sampler changes.
        let mut rng = StdRng::seed_from_u64(seed ^ 0x0e1f_ec70_5747_a127);
        let pos = match start {
            Start::Anywhere => [
                rng.random_range(0.1..0.9),
                rng.random_range(0.1..0.9),
                rng.random_range(START_Z),
            ],
            Start::OverTarget => {
                let c = scene.target().centre;
                // Uniform in the disc: radius by the square root of a uniform draw.
                let r = OVER_TARGET_RADIUS_PX / MAIN_SIZE as f64 * rng.random::<f64>().sqrt();
                let phi = std::f64::consts::TAU * rng.random::<f64>();
                [
                    c[0] + r * phi.cos(),
                    c[1] + r * phi.sin(),
                    rng.random_range(OVER_TARGET_Z),
                ]
            }
        };
        let effector = Effector { pos, closed: false };
        Self {
            start,
            scene,
            effector,
            steps: 0,
            done: false,
            success: false,
        }
    }

    /// Starts episode `seed` and returns its first observation.
    pub fn reset(&mut self, seed: u64) -> SimFrame {
        *self = Self::with_start(seed, self.start);
        self.observe()
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn instruction(&self) -> &str {
        &self.scene.instruction
    }

    pub fn effector(&self) -> &Effector {
        &self.effector
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Renders the camera for the current state.
    pub fn observe(&self) -> SimFrame {
        let [x, y, z] = self.effector.pos;
        SimFrame {
            image: render_main(&self.scene, &self.effector),
            state: [
                x as f32,
                y as f32,
                z as f32,
                if self.effector.closed { 1.0 } else { 0.0 },
            ],
            task_box: self.scene.task_box(),
            tight_box: self.scene.tight_box(),
        }
    }

    /// Applies one action and checks for a touch, without rendering (the expert and success-rate
    /// checks run thousands of steps).
    pub fn advance(&mut self, action: [f32; ACTION_DIM]) -> Result<Progress, SimError> {
        if self.done {
            return Err(SimError::EpisodeOver { steps: self.steps });
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(SimError::BadAction {
                index: i,
                value: action[i],
            });
        }
        let c = |a: f32| (a as f64).clamp(-1.0, 1.0);
        let p = &mut self.effector.pos;
        p[0] = (p[0] + c(action[0]) * XY_STEP).clamp(0.0, 1.0);
        p[1] = (p[1] + c(action[1]) * XY_STEP).clamp(0.0, 1.0);
        p[2] = (p[2] + c(action[2]) * Z_STEP).clamp(0.0, Z_MAX);
        self.effector.closed = action[3] > 0.0;
        self.steps += 1;
        if self.effector.pos[2] <= Z_CONTACT && self.effector.closed {
            self.done = true;
            self.success = is_hit(&self.scene, &self.effector);
        } else if self.steps >= MAX_STEPS {
            self.done = true;
        }
        Ok(Progress {
            done: self.done,
            success: self.success,
            steps: self.steps,
        })
    }

    /// [`Env::advance`], then the new observation.
    pub fn step(&mut self, action: [f32; ACTION_DIM]) -> Result<StepResult, SimError> {
        let p = self.advance(action)?;
        Ok(StepResult {
            obs: self.observe(),
            done: p.done,
            success: p.success,
        })
    }
}

/// Horizontal distance from the effector to the red plate's button, in camera pixels.
pub fn detail_distance_px(scene: &Scene, e: &Effector) -> f64 {
    let d = scene.detail_point();
    (e.pos[0] - d[0]).hypot(e.pos[1] - d[1]) * MAIN_SIZE as f64
}

/// Whether a press at the effector's position hits the button.
pub fn is_hit(scene: &Scene, e: &Effector) -> bool {
    detail_distance_px(scene, e) <= SUCCESS_RADIUS_PX
}

/// Horizontal distance from the effector to the red plate's centre, in camera pixels.
pub fn plate_distance_px(scene: &Scene, e: &Effector) -> f64 {
    let c = scene.target().centre;
    (e.pos[0] - c[0]).hypot(e.pos[1] - c[1]) * MAIN_SIZE as f64
}

/// `p − the red plate's centre` for a table point `p` (x, y), in camera pixels.
pub fn plate_offset_px(scene: &Scene, p: [f64; 2]) -> [f64; 2] {
    let c = scene.target().centre;
    let px = MAIN_SIZE as f64;
    [(p[0] - c[0]) * px, (p[1] - c[1]) * px]
}

/// Names of the privileged state dimensions ([`button_offset`]) a diagnostic appends to
/// `observation.state`.
pub const PRIVILEGED_STATE_NAMES: [&str; 2] = ["button_dx", "button_dy"];

/// The red plate's button minus its centre (x, y, world units): the answer to the task's
/// precision part. Appended to the state by the privileged-state control (`atvla demo record
/// --privileged-state`, `atvla eval sim --privileged-state`), which asks whether a policy
/// follows the button when it is handed over as a number rather than read from pixels.
pub fn button_offset(scene: &Scene) -> [f32; 2] {
    let (b, c) = (scene.detail_point(), scene.target().centre);
    [(b[0] - c[0]) as f32, (b[1] - c[1]) as f32]
}

/// Whether the effector is over the red plate ("reach": coarse localisation succeeded).
pub fn over_plate(scene: &Scene, e: &Effector) -> bool {
    plate_distance_px(scene, e) <= PLATE_RADIUS_PX
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::PX;

    /// Drives the effector straight to `goal` (world x, y) at hover height, then touches down.
    fn touch_at(env: &mut Env, goal: [f64; 2]) -> Progress {
        loop {
            let e = env.effector().pos;
            let a = |d: f64, s: f64| (d / s).clamp(-1.0, 1.0) as f32;
            let (dx, dy) = (goal[0] - e[0], goal[1] - e[1]);
            let aligned = dx.hypot(dy) < 1e-6;
            let dz = if aligned { -1.0 } else { a(0.1 - e[2], Z_STEP) };
            let p = env
                .advance([
                    a(dx, XY_STEP),
                    a(dy, XY_STEP),
                    dz,
                    if aligned { 1.0 } else { -1.0 },
                ])
                .unwrap();
            if p.done {
                return p;
            }
        }
    }

    #[test]
    fn a_press_on_the_button_succeeds_and_a_near_miss_fails() {
        for seed in 0..20 {
            let d = Env::new(seed).scene().detail_point();
            let mut hit = Env::new(seed);
            // Half a pixel inside and outside the success radius, diagonally.
            let (inside, outside) = (
                (SUCCESS_RADIUS_PX - 0.5) / 2f64.sqrt() * PX,
                (SUCCESS_RADIUS_PX + 0.5) / 2f64.sqrt() * PX,
            );
            let p = touch_at(&mut hit, [d[0] + inside, d[1] - inside]);
            assert!(p.done && p.success, "seed {seed}: 15.5 px off is a hit");
            assert!(over_plate(hit.scene(), hit.effector()));
            let mut miss = Env::new(seed);
            let p = touch_at(&mut miss, [d[0] + outside, d[1] + outside]);
            assert!(p.done && !p.success, "seed {seed}: 16.5 px off is a miss");
        }
        // The plate's centre is on the plate, and misses the button whenever it is > 16 px off.
        let mut missed = 0;
        for seed in 0..200 {
            let mut centre = Env::new(seed);
            let c = centre.scene().target().centre;
            let far = detail_distance_px(
                centre.scene(),
                &Effector {
                    pos: [c[0], c[1], 0.0],
                    closed: true,
                },
            );
            let p = touch_at(&mut centre, c);
            assert_eq!(p.success, far <= SUCCESS_RADIUS_PX, "seed {seed}");
            assert!(over_plate(centre.scene(), centre.effector()));
            missed += usize::from(!p.success);
        }
        assert!(missed > 100, "{missed}");
    }

    #[test]
    fn lowering_without_closing_is_no_touch_and_the_limit_ends_the_episode() {
        let mut env = Env::new(3);
        for t in 1..=MAX_STEPS {
            let p = env.advance([0.0, 0.0, -1.0, -1.0]).unwrap();
            assert_eq!(p.done, t == MAX_STEPS);
            assert!(!p.success);
        }
        assert_eq!(env.effector().pos[2], 0.0);
        assert!(matches!(
            env.advance([0.0; 4]),
            Err(SimError::EpisodeOver { steps: 60 })
        ));
        let mut env = Env::new(3);
        let e = env
            .advance([0.0, f32::NAN, 0.0, 0.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("action[1]") && e.contains("NaN"), "{e}");
    }

    #[test]
    fn actions_are_clipped_per_step() {
        let mut env = Env::new(5);
        let before = env.effector().pos;
        env.advance([7.0, -7.0, 0.5, -1.0]).unwrap();
        let after = env.effector().pos;
        let moved = |i: usize| after[i] - before[i];
        // Clamped to the table edge at most, never more than one step.
        assert!(moved(0) <= XY_STEP + 1e-12 && moved(0) > 0.0);
        assert!(-moved(1) <= XY_STEP + 1e-12 && moved(1) < 0.0);
        assert!((moved(2) - 0.5 * Z_STEP).abs() < 1e-12);
    }

    #[test]
    fn the_same_seed_gives_the_same_frames() {
        let run = |seed: u64| {
            let mut env = Env::new(seed);
            let mut obs = vec![env.reset(seed)];
            for a in [[0.3, -0.2, -0.5, -1.0], [-1.0, 0.4, 0.2, 1.0]] {
                obs.push(env.step(a).unwrap().obs);
            }
            obs
        };
        let (a, b) = (run(11), run(11));
        assert_eq!(a, b);
        let c = run(12);
        assert_ne!(a[0].image, c[0].image);
        assert_eq!(a[0].image.data.len(), 448 * 448 * 3);
    }

    /// The over-target start is on the red plate near its centre, just above hover height, in
    /// the same layout as the default start; a reset keeps the start it was made with.
    #[test]
    fn the_over_target_start_is_just_above_the_plate_in_the_same_layout() {
        for seed in 0..200 {
            let env = Env::with_start(seed, Start::OverTarget);
            assert_eq!(env.scene(), Env::new(seed).scene());
            let d = plate_distance_px(env.scene(), env.effector());
            assert!(d <= OVER_TARGET_RADIUS_PX, "seed {seed}: {d} px");
            let z = env.effector().pos[2];
            assert!(OVER_TARGET_Z.contains(&z), "seed {seed}: z {z}");
            assert!(over_plate(env.scene(), env.effector()));
        }
        let mut env = Env::with_start(3, Start::OverTarget);
        env.reset(4);
        assert_eq!(
            env.effector(),
            Env::with_start(4, Start::OverTarget).effector()
        );
        assert_eq!("over-target".parse::<Start>(), Ok(Start::OverTarget));
        assert_eq!(Start::Anywhere.to_string(), "anywhere");
        assert!("nearby".parse::<Start>().is_err());
    }
}
