//! Expert demonstrations as a LeRobot v3.0 dataset (PNG frames in parquet, written by
//! `atvla_dataset::writer`), with the ground-truth task-relevant box of every frame in
//! `<root>/boxes.jsonl` (the `atvla_dataset::boxes` sidecar) and each episode's seed in
//! `<root>/seeds.json`, so closed-loop evaluation can hold those layouts out.
//!
//! Feature keys are LeRobot's names (`observation.images.image`, `observation.state`, `action`),
//! so `atvla_dataset::keymap::KeyMap::detect` picks the `lerobot-single-camera` key map and the
//! `tabletop` embodiment preset reads the mapped keys. Each sidecar line carries b^gt (`box`, the
//! smallest window's square around the red plate), the plate's tight box (`tight_box`) and the
//! button's (`detail_box`, the decisive detail).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use atvla_dataset::writer::{DatasetWriter, FeatureSpec, Frame, WriterConfig};
use serde_json::json;

use crate::env::{
    button_offset, Env, SimFrame, Start, ACTION_DIM, MAX_STEPS, PRIVILEGED_STATE_NAMES, STATE_DIM,
};
use crate::expert::{Expert, ExpertConfig};
use crate::scene::{Scene, MAIN_SIZE};
use crate::SimError;

pub const MAIN_CAMERA: &str = "observation.images.image";
pub const STATE_KEY: &str = "observation.state";
pub const ACTION_KEY: &str = "action";
pub const BOXES_FILE: &str = "boxes.jsonl";
pub const SEEDS_FILE: &str = "seeds.json";
pub const ROBOT_TYPE: &str = "atvla-tabletop";

#[derive(Debug, Clone, PartialEq)]
pub struct RecordConfig {
    pub expert: ExpertConfig,
    /// Frames per second written to `info.json` (one step per frame).
    pub fps: u32,
    /// Also record the expert's failed episodes (default: only successes are demonstrations).
    pub keep_failures: bool,
    /// Where each episode's effector starts (default: anywhere, the demo's task).
    pub start: Start,
    /// Append the scene's [`button_offset`] to `observation.state` (6 dims, the
    /// privileged-state control; default off: the task's 4).
    pub privileged_state: bool,
    /// Where the sidecar's `box` is centred (default: the red plate, b^gt).
    pub box_on: BoxOn,
}

/// The centre of the sidecar's `box`: the red plate (b^gt, the task's) or its button (the
/// control that hands the crop branch the answer by the crop's position; `tight_box` stays the
/// plate's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BoxOn {
    #[default]
    Plate,
    Button,
}

impl BoxOn {
    /// The names `FromStr` reads, as the CLI spells them.
    pub const NAMES: [&'static str; 2] = ["plate", "button"];
}

impl std::str::FromStr for BoxOn {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "plate" => Ok(BoxOn::Plate),
            "button" => Ok(BoxOn::Button),
            _ => Err(format!(
                "unknown box centre `{s}`: one of {}",
                BoxOn::NAMES.join(", ")
            )),
        }
    }
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            expert: ExpertConfig::default(),
            fps: 10,
            keep_failures: false,
            start: Start::Anywhere,
            privileged_state: false,
            box_on: BoxOn::Plate,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct RecordSummary {
    pub root: PathBuf,
    pub boxes: PathBuf,
    /// Seed of each written episode, by episode index.
    pub episode_seeds: Vec<u64>,
    /// Seeds whose expert episode failed (not written unless `keep_failures`).
    pub failed_seeds: Vec<u64>,
    pub frames: usize,
}

/// The writer's features: the camera at native size, state (with the privileged dims when
/// asked) and action.
pub fn writer_config(fps: u32, privileged_state: bool) -> WriterConfig {
    let names = |n: &[&str]| Some(n.iter().map(|s| (*s).to_owned()).collect());
    let mut state_names = vec!["x", "y", "z", "gripper"];
    debug_assert_eq!(state_names.len(), STATE_DIM);
    if privileged_state {
        state_names.extend(PRIVILEGED_STATE_NAMES);
    }
    let features = BTreeMap::from([
        (
            MAIN_CAMERA.to_owned(),
            FeatureSpec::Image {
                height: MAIN_SIZE,
                width: MAIN_SIZE,
            },
        ),
        (
            STATE_KEY.to_owned(),
            FeatureSpec::Vector {
                dim: state_names.len(),
                names: names(&state_names),
            },
        ),
        (
            ACTION_KEY.to_owned(),
            FeatureSpec::Vector {
                dim: ACTION_DIM,
                names: names(&["dx", "dy", "dz", "gripper"]),
            },
        ),
    ]);
    WriterConfig {
        fps,
        robot_type: Some(ROBOT_TYPE.to_owned()),
        features,
    }
}

/// One expert episode: each observation with the action the expert took from it.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertEpisode {
    pub seed: u64,
    pub instruction: String,
    pub steps: Vec<(SimFrame, [f32; ACTION_DIM])>,
    pub success: bool,
}

/// Runs and renders the expert on episode `seed`.
pub fn expert_episode(seed: u64, cfg: &ExpertConfig) -> Result<ExpertEpisode, SimError> {
    expert_episode_from(seed, Start::Anywhere, cfg)
}

/// [`expert_episode`] with the effector starting as `start` says.
pub fn expert_episode_from(
    seed: u64,
    start: Start,
    cfg: &ExpertConfig,
) -> Result<ExpertEpisode, SimError> {
    let mut env = Env::with_start(seed, start);
    let mut expert = Expert::new(seed, cfg.clone());
    let mut obs = env.observe();
    let mut steps = Vec::new();
    let mut success = false;
    for _ in 0..MAX_STEPS {
        let a = expert.act(env.scene(), env.effector());
        let r = env.step(a)?;
        steps.push((std::mem::replace(&mut obs, r.obs), a));
        if r.done {
            success = r.success;
            break;
        }
    }
    Ok(ExpertEpisode {
        seed,
        instruction: env.instruction().to_owned(),
        steps,
        success,
    })
}

/// Records the expert on `seeds` into a new dataset at `out_dir` (which must not exist or be
/// empty), plus the box and seed sidecars.
pub fn record_demos(
    out_dir: &Path,
    seeds: &[u64],
    cfg: &RecordConfig,
) -> Result<RecordSummary, SimError> {
    if seeds.is_empty() {
        return Err(SimError::NoSeeds);
    }
    let mut writer = DatasetWriter::create(out_dir, writer_config(cfg.fps, cfg.privileged_state))?;
    let mut boxes = String::new();
    let mut summary = RecordSummary {
        root: out_dir.to_owned(),
        boxes: out_dir.join(BOXES_FILE),
        episode_seeds: Vec::new(),
        failed_seeds: Vec::new(),
        frames: 0,
    };
    // Episodes are rendered on every core in batches and written in seed order, so the dataset
    // does not depend on the thread count.
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let episodes = seeds
        .chunks(4 * threads)
        .map(|part| render_batch(part, cfg.start, &cfg.expert, threads));
    for batch in episodes {
        for episode in batch? {
            let ExpertEpisode {
                seed,
                instruction: task,
                steps,
                success,
            } = episode;
            if !success {
                summary.failed_seeds.push(seed);
                if !cfg.keep_failures {
                    continue;
                }
            }
            let ep = summary.episode_seeds.len();
            // The layout is the seed's whatever the start, so the offset is the episode's.
            let scene = Scene::generate(seed);
            let extra = cfg.privileged_state.then(|| button_offset(&scene));
            for (t, (obs, action)) in steps.into_iter().enumerate() {
                let line = json!({
                    "episode_index": ep,
                    "frame_index": t,
                    "camera": MAIN_CAMERA,
                    "box": match cfg.box_on {
                        BoxOn::Plate => obs.task_box,
                        BoxOn::Button => scene.button_box(),
                    }
                    .to_f32(),
                    "tight_box": obs.tight_box.to_f32(),
                    "detail_box": scene.detail_box().to_f32(),
                });
                boxes.push_str(&line.to_string());
                boxes.push('\n');
                writer.add_frame(Frame {
                    images: BTreeMap::from([(MAIN_CAMERA.to_owned(), obs.image)]),
                    vectors: BTreeMap::from([
                        (STATE_KEY.to_owned(), state_row(&obs.state, extra)),
                        (ACTION_KEY.to_owned(), action.to_vec()),
                    ]),
                    task: task.clone(),
                })?;
                summary.frames += 1;
            }
            writer.save_episode()?;
            summary.episode_seeds.push(seed);
        }
    }
    if summary.episode_seeds.is_empty() {
        return Err(SimError::NothingRecorded(seeds.len()));
    }
    writer.finalize()?;
    write_file(&summary.boxes, boxes.as_bytes())?;
    let seeds_json = json!(summary.episode_seeds).to_string();
    write_file(&out_dir.join(SEEDS_FILE), seeds_json.as_bytes())?;
    Ok(summary)
}

/// One frame's `observation.state`: the effector's, then the privileged dims if any.
pub fn state_row(state: &[f32; STATE_DIM], privileged: Option<[f32; 2]>) -> Vec<f32> {
    let mut v = state.to_vec();
    v.extend(privileged.into_iter().flatten());
    v
}

/// The expert episodes of `seeds`, rendered on up to `threads` threads, in the order given.
fn render_batch(
    seeds: &[u64],
    start: Start,
    cfg: &ExpertConfig,
    threads: usize,
) -> Result<Vec<ExpertEpisode>, SimError> {
    let per = seeds.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = seeds
            .chunks(per)
            .map(|part| {
                s.spawn(move || {
                    part.iter()
                        .map(|&seed| expert_episode_from(seed, start, cfg))
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .collect();
        let mut out = Vec::with_capacity(seeds.len());
        for h in handles {
            out.extend(h.join().map_err(|_| SimError::RenderPanicked)??);
        }
        Ok(out)
    })
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    let io = |source| SimError::Io {
        path: path.to_owned(),
        source,
    };
    let mut f = std::fs::File::create(path).map_err(io)?;
    f.write_all(bytes).map_err(io)
}
