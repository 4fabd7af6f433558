//! Episodes of the tabletop task under a controller, replanning every `h` steps as a deployed
//! chunked policy does (LIBERO's clients execute 5 of π0's 50 actions per query).

use std::time::Instant;

use atvla::data::image::RgbImage;
use atvla::policy::atvla::AtvlaPolicy;
use atvla::policy::gate::Gate;
use atvla_embodiment::Embodiment;
use atvla_sim::env::{
    detail_distance_px, over_plate, plate_distance_px, plate_offset_px, Env, SimFrame, Start,
    ACTION_DIM,
};
use atvla_sim::expert::{Expert, ExpertConfig};
use atvla_types::{ExternalCrop, Observation};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// What one controller call decided.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Call {
    /// The gate fired (`U_t > τ`, or always).
    pub fired: bool,
    /// The chunk came from the refined (crop-augmented) path.
    pub refined: bool,
    /// The gate fired but the rollout was invalid (the base chunk was executed).
    pub invalid: bool,
    /// `U_t`, when K ≥ 2.
    pub uncertainty: Option<f64>,
    /// The crop box as fractions of the camera's original frame, when a crop was taken.
    pub crop_box: Option<[f32; 4]>,
    /// Whether that crop contains the red plate's button.
    #[serde(default)]
    pub crop_hit: Option<bool>,
    /// Horizontal distance from the effector to the red plate's centre when the call was made
    /// (px at 448).
    #[serde(default)]
    pub plate_distance_px: f64,
    /// Wall time of the call.
    pub secs: f64,
}

/// One call's actions and what it decided.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Robot actions `[Δx, Δy, Δz, gripper]`, in execution order.
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub call: Call,
}

/// Something that answers an observation with a chunk of robot actions.
pub trait Controller {
    /// Called before episode `seed` starts.
    fn reset(&mut self, seed: u64);
    fn plan(&mut self, env: &Env, obs: &SimFrame) -> Result<Plan>;
}

/// Where the refinement crop of a fired call comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CropSource {
    /// The policy's own: attention rollout → contrastive window search (mode `atvla`), or none.
    Policy,
    /// The frame's ground-truth box b^gt, padded as the ground-truth crops of training are
    /// (`PixelBox::pad_clip`): an oracle detector, the paper's cropping baseline with a
    /// box that does not come from the policy's attention (the upper bound of looking closer).
    Oracle,
    /// The same window moved onto the grey plate farthest from the red one (is it the crop's
    /// content that helps?).
    Distractor,
    /// The same window centred on the red plate's button (`Scene::button_box`): a crop whose
    /// position is the answer, for a policy trained on `atvla demo record --box-on button`.
    Button,
}

impl CropSource {
    /// The names `FromStr` reads, as the CLI spells them.
    pub const NAMES: [&'static str; 4] = ["policy", "oracle", "distractor", "button"];
}

impl std::str::FromStr for CropSource {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "policy" => Ok(CropSource::Policy),
            "oracle" => Ok(CropSource::Oracle),
            "distractor" => Ok(CropSource::Distractor),
            "button" => Ok(CropSource::Button),
            _ => Err(format!(
                "unknown crop `{s}`: one of {}",
                CropSource::NAMES.join(", ")
            )),
        }
    }
}

/// The policy as `atvla serve` runs it: the embodiment's state transform, `AtvlaPolicy::infer`,
/// the embodiment's action transform (unnormalise, keep the robot's dims).
pub struct PolicyController {
    pub policy: AtvlaPolicy,
    pub embodiment: Embodiment,
    pub crop: CropSource,
    /// Fire with this probability on each call, whatever `U_t` is (the random gate at a given
    /// trigger rate: is `U_t` better than chance at choosing when?). Draws come from the
    /// episode's seed, so rows are paired and reproducible.
    pub random_gate: Option<f64>,
    /// Append the scene's button offset to the state (`atvla_sim::env::button_offset`): the
    /// privileged-state control, for a policy trained on `atvla demo record
    /// --privileged-state` demonstrations.
    pub privileged_state: bool,
    rng: StdRng,
}

impl PolicyController {
    pub fn new(
        policy: AtvlaPolicy,
        embodiment: Embodiment,
        crop: CropSource,
        random_gate: Option<f64>,
    ) -> Self {
        Self {
            policy,
            embodiment,
            crop,
            random_gate,
            privileged_state: false,
            rng: StdRng::seed_from_u64(0),
        }
    }
}

/// The grey plate farthest from the red one (its window is the least likely to still hold the
/// red plate's button; the report's crop-hit column says how often it does).
pub fn farthest_distractor(scene: &atvla_sim::Scene) -> Option<usize> {
    let t = scene.target().centre;
    (0..scene.plates.len())
        .filter(|&i| i != scene.target)
        .max_by(|&a, &b| {
            let d = |i: usize| {
                let c = scene.plates[i].centre;
                (c[0] - t[0]).hypot(c[1] - t[1])
            };
            d(a).total_cmp(&d(b))
        })
}

/// Whether normalised box `b` (fractions of a 448² frame) contains world point `p`.
pub fn box_contains(b: [f32; 4], p: [f64; 2]) -> bool {
    let [x1, y1, x2, y2] = b.map(f64::from);
    (x1..=x2).contains(&p[0]) && (y1..=y2).contains(&p[1])
}

/// The raw state a policy is handed: the effector's `[x, y, z, gripper]`, then, for the
/// privileged-state control, the scene's button offset (as `atvla demo record
/// --privileged-state` writes it).
pub fn policy_state(env: &Env, obs: &SimFrame, privileged: bool) -> Vec<f64> {
    let extra = privileged.then(|| atvla_sim::env::button_offset(env.scene()));
    atvla_sim::record::state_row(&obs.state, extra)
        .into_iter()
        .map(f64::from)
        .collect()
}

impl Controller for PolicyController {
    /// The sampler noise (and the random gate) of episode `seed` start from the seed, so
    /// episodes are independent of the order they run in.
    fn reset(&mut self, seed: u64) {
        self.policy.reset_noise(seed);
        self.rng = StdRng::seed_from_u64(seed ^ 0x7a4d_0c9a_7e11_9a7e);
    }

    fn plan(&mut self, env: &Env, obs: &SimFrame) -> Result<Plan> {
        let t0 = Instant::now();
        if let Some(p) = self.random_gate {
            let fire = self.rng.random::<f64>() < p;
            self.policy.cfg.gate = if fire { Gate::Always } else { Gate::Never };
        }
        let raw = policy_state(env, obs, self.privileged_state);
        let state = self
            .embodiment
            .state(raw)
            .map_err(|e| Error::Embodiment(e.to_string()))?;
        let (w, h) = (obs.image.width, obs.image.height);
        let external_box = match self.crop {
            CropSource::Policy => None,
            CropSource::Oracle => Some(obs.task_box.pad_clip(w, h)),
            CropSource::Distractor => {
                let i = farthest_distractor(env.scene())
                    .ok_or_else(|| Error::Config("the scene has no distractor".into()))?;
                Some(env.scene().window_on(i).pad_clip(w, h))
            }
            CropSource::Button => Some(env.scene().button_box().pad_clip(w, h)),
        };
        let out = self.policy.infer(&Observation {
            images: vec![Some(obs.image.clone())],
            state: state.model.clone(),
            prompt: env.instruction().to_string(),
            crop: external_box.map(|bbox| ExternalCrop { camera: 0, bbox }),
        })?;
        let acts = self
            .embodiment
            .actions(&out.actions, out.horizon, out.action_dim, &state.raw)
            .map_err(|e| Error::Embodiment(e.to_string()))?;
        if acts.dim != ACTION_DIM {
            return Err(Error::Config(format!(
                "the embodiment gives {}-dim actions, the tabletop takes {ACTION_DIM}",
                acts.dim
            )));
        }
        let actions = acts
            .data
            .chunks_exact(ACTION_DIM)
            .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32, r[3] as f32])
            .collect();
        let d = &out.diagnostics;
        let crop_box = d.crop.filter(|c| c.camera == 0).map(|c| c.box_normalized);
        let button = env.scene().detail_point();
        Ok(Plan {
            actions,
            call: Call {
                fired: d.fired,
                refined: d.refined,
                invalid: d.invalid_reason.is_some(),
                uncertainty: d.uncertainty,
                crop_box,
                crop_hit: crop_box.map(|b| box_contains(b, button)),
                plate_distance_px: plate_distance_px(env.scene(), env.effector()),
                secs: t0.elapsed().as_secs_f64(),
            },
        })
    }
}

/// The scripted expert (privileged: it reads the scene), one action per call: the reference that
/// checks the loop itself.
pub struct ExpertController {
    cfg: ExpertConfig,
    expert: Expert,
}

impl ExpertController {
    pub fn new(cfg: ExpertConfig) -> Self {
        Self {
            expert: Expert::new(0, cfg.clone()),
            cfg,
        }
    }
}

impl Controller for ExpertController {
    /// The expert of episode `seed` (its noise stream is the episode's, as when recording).
    fn reset(&mut self, seed: u64) {
        self.expert = Expert::new(seed, self.cfg.clone());
    }

    fn plan(&mut self, env: &Env, _obs: &SimFrame) -> Result<Plan> {
        Ok(Plan {
            actions: vec![self.expert.act(env.scene(), env.effector())],
            call: Call {
                plate_distance_px: plate_distance_px(env.scene(), env.effector()),
                ..Call::default()
            },
        })
    }
}

/// How episodes run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// `h`: actions executed per call (fewer if the chunk is shorter).
    pub replan: usize,
    /// Keep the frame each call saw (for [`crate::filmstrip`]).
    pub keep_frames: bool,
    /// Where each episode's effector starts.
    pub start: Start,
}

/// One episode.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Episode {
    pub seed: u64,
    pub success: bool,
    pub steps: usize,
    pub instruction: String,
    /// Horizontal distance from the effector to the button when the episode ended (px at 448;
    /// success needs a press within `SUCCESS_RADIUS_PX`).
    pub final_distance_px: f64,
    /// The episode ended with the effector over the red plate (coarse localisation succeeded).
    #[serde(default)]
    pub reached: bool,
    /// Where the effector ended, from the red plate's centre (px at 448, x and y).
    #[serde(default)]
    pub final_offset_px: [f64; 2],
    /// Where the button is, from the red plate's centre (px at 448): what a policy that reads
    /// the button moves by after reaching the centre ([`Summary::aim_slope`]).
    #[serde(default)]
    pub button_offset_px: [f64; 2],
    pub calls: Vec<Call>,
    /// The main-camera frame each call saw (when kept).
    #[serde(skip)]
    pub frames: Vec<RgbImage>,
}

/// Runs episode `seed` to its end (a touch or the step limit).
pub fn run_episode(ctrl: &mut dyn Controller, seed: u64, cfg: &LoopConfig) -> Result<Episode> {
    if cfg.replan == 0 {
        return Err(Error::Config("replan must be at least 1 action".into()));
    }
    ctrl.reset(seed);
    let mut env = Env::with_start(seed, cfg.start);
    let mut obs = env.observe();
    let mut calls = Vec::new();
    let mut frames = Vec::new();
    loop {
        let plan = ctrl.plan(&env, &obs)?;
        if plan.actions.is_empty() {
            return Err(Error::Config("the controller returned no action".into()));
        }
        if cfg.keep_frames {
            frames.push(obs.image.clone());
        }
        calls.push(plan.call);
        for a in plan.actions.iter().take(cfg.replan) {
            let r = env.step(*a)?;
            obs = r.obs;
            if r.done {
                return Ok(Episode {
                    seed,
                    success: r.success,
                    steps: env.steps(),
                    instruction: env.instruction().to_string(),
                    final_distance_px: detail_distance_px(env.scene(), env.effector()),
                    reached: over_plate(env.scene(), env.effector()),
                    final_offset_px: {
                        let [x, y, _] = env.effector().pos;
                        plate_offset_px(env.scene(), [x, y])
                    },
                    button_offset_px: plate_offset_px(env.scene(), env.scene().detail_point()),
                    calls,
                    frames,
                });
            }
        }
    }
}

/// How far a policy's final position follows the button: the least-squares slope `β` of the
/// final offsets `f` on the button offsets `b` (both from the red plate's centre, x and y
/// pooled, through the origin: `f ≈ β·b`), and its standard error, over `episodes` that ended
/// over the plate. 1: it goes to the button; 0: to the plate's centre whatever the button, as a
/// policy blind to the button does. `None` with no such episode or no button offset.
pub fn aim_slope(episodes: &[Episode]) -> Option<(f64, f64)> {
    let pairs: Vec<(f64, f64)> = episodes
        .iter()
        .filter(|e| e.reached)
        .flat_map(|e| (0..2).map(move |i| (e.button_offset_px[i], e.final_offset_px[i])))
        .collect();
    let sbb: f64 = pairs.iter().map(|(b, _)| b * b).sum();
    if pairs.len() < 2 || sbb <= 0.0 {
        return None;
    }
    let beta = pairs.iter().map(|(b, f)| b * f).sum::<f64>() / sbb;
    let rss: f64 = pairs.iter().map(|(b, f)| (f - beta * b).powi(2)).sum();
    Some((beta, (rss / (pairs.len() - 1) as f64 / sbb).sqrt()))
}

/// The Wilson score interval of `k` successes in `n` trials at normal quantile `z` (1.96 for
/// 95 %): unlike the normal approximation it stays inside [0, 1] and is informative at 0 or n.
pub fn wilson_interval(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// What a set of episodes measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub success_ci95: (f64, f64),
    pub calls: usize,
    /// Calls whose gate fired / all calls.
    pub trigger_rate: f64,
    /// Calls that executed a refined chunk / all calls.
    pub refine_rate: f64,
    /// Fired calls whose rollout was invalid.
    pub invalid_rollouts: usize,
    pub steps: usize,
    /// Controller wall time per environment step (s).
    pub secs_per_step: f64,
    /// Mean wall time of calls that did not / did refine (s; `None` without such calls).
    pub secs_per_base_call: Option<f64>,
    pub secs_per_refined_call: Option<f64>,
    /// Median of [`Episode::final_distance_px`]: how close the misses came.
    pub median_final_distance_px: f64,
    /// Episodes that ended over the red plate / all (coarse localisation).
    #[serde(default)]
    pub reach_rate: f64,
    /// Refined calls whose crop contains the button / refined calls with a crop (`None` without
    /// such calls).
    #[serde(default)]
    pub crop_hit_rate: Option<f64>,
    /// [`aim_slope`]: how far the final position follows the button (1) rather than the
    /// plate's centre (0), over the episodes that reached the plate, with its standard error.
    #[serde(default)]
    pub aim_slope: Option<f64>,
    #[serde(default)]
    pub aim_slope_se: Option<f64>,
}

impl Summary {
    /// The aim slope for a table: `β ± se`, `-` when undefined.
    pub fn aim_text(&self) -> String {
        match (self.aim_slope, self.aim_slope_se) {
            (Some(b), Some(se)) => format!("{b:.2} ± {se:.2}"),
            _ => "-".into(),
        }
    }

    pub fn of(episodes: &[Episode]) -> Self {
        let n = episodes.len();
        let successes = episodes.iter().filter(|e| e.success).count();
        let calls: Vec<&Call> = episodes.iter().flat_map(|e| &e.calls).collect();
        let steps: usize = episodes.iter().map(|e| e.steps).sum();
        let frac = |k: usize| {
            if calls.is_empty() {
                0.0
            } else {
                k as f64 / calls.len() as f64
            }
        };
        let mean = |f: &dyn Fn(&Call) -> bool| {
            let xs: Vec<f64> = calls.iter().filter(|c| f(c)).map(|c| c.secs).collect();
            (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
        };
        let total: f64 = calls.iter().map(|c| c.secs).sum();
        let aim = aim_slope(episodes);
        Self {
            episodes: n,
            successes,
            success_rate: if n == 0 {
                0.0
            } else {
                successes as f64 / n as f64
            },
            success_ci95: wilson_interval(successes, n, 1.96),
            calls: calls.len(),
            trigger_rate: frac(calls.iter().filter(|c| c.fired).count()),
            refine_rate: frac(calls.iter().filter(|c| c.refined).count()),
            invalid_rollouts: calls.iter().filter(|c| c.invalid).count(),
            steps,
            secs_per_step: if steps == 0 {
                0.0
            } else {
                total / steps as f64
            },
            secs_per_base_call: mean(&|c| !c.refined),
            secs_per_refined_call: mean(&|c| c.refined),
            median_final_distance_px: median(episodes.iter().map(|e| e.final_distance_px)),
            reach_rate: if n == 0 {
                0.0
            } else {
                episodes.iter().filter(|e| e.reached).count() as f64 / n as f64
            },
            crop_hit_rate: {
                let hits: Vec<bool> = calls
                    .iter()
                    .filter(|c| c.refined)
                    .filter_map(|c| c.crop_hit)
                    .collect();
                (!hits.is_empty())
                    .then(|| hits.iter().filter(|&&h| h).count() as f64 / hits.len() as f64)
            },
            aim_slope: aim.map(|a| a.0),
            aim_slope_se: aim.map(|a| a.1),
        }
    }
}

/// The median (mean of the middle two for an even count; 0 for none).
fn median(xs: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = xs.collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Runs every seed with `ctrl`, calling `on_episode` after each.
pub fn evaluate(
    seeds: &[u64],
    cfg: &LoopConfig,
    ctrl: &mut dyn Controller,
    on_episode: &mut dyn FnMut(&Episode),
) -> Result<(Vec<Episode>, Summary)> {
    let mut episodes = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let ep = run_episode(ctrl, seed, cfg)?;
        on_episode(&ep);
        episodes.push(ep);
    }
    let summary = Summary::of(&episodes);
    Ok((episodes, summary))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_privileged_state_is_the_effector_then_the_button_offset() {
        let env = Env::with_start(7, atvla_sim::Start::OverTarget);
        let obs = env.observe();
        let plain = policy_state(&env, &obs, false);
        assert_eq!(plain, obs.state.map(f64::from).to_vec());
        let p = policy_state(&env, &obs, true);
        assert_eq!(p[..4], plain[..]);
        // The offset in camera pixels is the one the aim slope regresses on.
        let b = env.scene().detail_point();
        let want = atvla_sim::env::plate_offset_px(env.scene(), b);
        let px = atvla_sim::scene::MAIN_SIZE as f64;
        assert_eq!(p.len(), 6);
        for i in 0..2 {
            assert!((p[4 + i] * px - want[i]).abs() < 1e-3, "{p:?} {want:?}");
        }
        assert!(p[4].abs() + p[5].abs() > 0.0);
    }

    #[test]
    fn wilson_interval_known_values() {
        // Standard table values (Wilson 1927; e.g. Newcombe 1998, Table I).
        let (lo, hi) = wilson_interval(0, 10, 1.96);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{lo} {hi}");
        let (lo, hi) = wilson_interval(5, 10, 1.96);
        assert!(
            (lo - 0.2366).abs() < 1e-4 && (hi - 0.7634).abs() < 1e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(10, 10, 1.96);
        assert!((lo - 0.7225).abs() < 1e-4 && hi == 1.0, "{lo} {hi}");
        assert_eq!(wilson_interval(0, 0, 1.96), (0.0, 1.0));
    }

    /// The slope reads the button's share in the final offsets, ignores the episodes that
    /// missed the plate, and is undefined without a button offset.
    #[test]
    fn aim_slope_is_the_share_of_the_button_offset_followed() {
        let ep = |b: [f64; 2], f: [f64; 2], reached: bool| Episode {
            seed: 0,
            success: false,
            steps: 1,
            instruction: String::new(),
            final_distance_px: 0.0,
            reached,
            final_offset_px: f,
            button_offset_px: b,
            calls: Vec::new(),
            frames: Vec::new(),
        };
        let half = [
            ep([4.0, -2.0], [2.0, -1.0], true),
            ep([-6.0, 8.0], [-3.0, 4.0], true),
            ep([10.0, 10.0], [-90.0, 40.0], false),
        ];
        let (beta, se) = aim_slope(&half).unwrap();
        assert!((beta - 0.5).abs() < 1e-12 && se < 1e-12, "{beta} {se}");
        // Blind: it ends at the plate's centre whatever the button.
        let blind = [
            ep([3.0, 0.0], [0.0, 0.0], true),
            ep([0.0, 5.0], [0.0, 0.0], true),
        ];
        assert_eq!(aim_slope(&blind).unwrap().0, 0.0);
        assert_eq!(aim_slope(&[ep([0.0, 0.0], [1.0, 1.0], true)]), None);
        assert_eq!(Summary::of(&half).aim_slope, Some(beta));
    }

    /// The loop with the scripted expert reproduces the expert's own success rate: stepping,
    /// termination and success come through unchanged.
    #[test]
    fn the_expert_through_the_loop_succeeds_as_it_does_alone() -> Result<()> {
        for start in [Start::Anywhere, Start::OverTarget] {
            let cfg = LoopConfig {
                replan: 1,
                keep_frames: false,
                start,
            };
            let seeds: Vec<u64> = (1000..1020).collect();
            let mut expert = ExpertController::new(ExpertConfig::default());
            let (eps, s) = evaluate(&seeds, &cfg, &mut expert, &mut |_| {})?;
            for e in &eps {
                let (ok, steps) =
                    atvla_sim::expert::rollout_from(e.seed, start, &ExpertConfig::default())?;
                assert_eq!((e.success, e.steps), (ok, steps), "{start} seed {}", e.seed);
                assert_eq!(e.calls.len(), e.steps, "one call per step at replan 1");
            }
            assert!(s.success_rate >= 0.9, "{start}: {s:?}");
            // The expert presses within 1.5 px of the button: it follows the button fully.
            let aim = s.aim_slope.expect("episodes over the plate");
            assert!((aim - 1.0).abs() < 0.1, "{start}: aim slope {aim}");
            assert_eq!(s.calls, s.steps);
        }
        Ok(())
    }
}
