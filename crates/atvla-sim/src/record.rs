//! Expert demonstrations as a LeRobot v3.0 dataset (PNG frames in parquet, written by
//! `atvla_dataset::writer`), with the ground-truth task-relevant box of every frame in
//! `<root>/boxes.jsonl` (the `atvla_dataset::boxes` sidecar) and each episode's seed in
//! `<root>/seeds.json`, so closed-loop evaluation can hold those layouts out.
//!
//! Feature keys are LeRobot's names (`observation.images.image`, `observation.state`, `action`),
//! so `atvla_dataset::keymap::KeyMap::detect` picks the `lerobot-single-camera` key map and the
//! `tabletop` embodiment preset reads the mapped keys. Each sidecar line carries b^gt (`box`, the
//! smallest window's square around the red plate) and the plate's tight box (`tight_box`).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use atvla_dataset::writer::{DatasetWriter, FeatureSpec, Frame, WriterConfig};
use serde_json::json;

use crate::env::{Env, SimFrame, Start, ACTION_DIM, MAX_STEPS, STATE_DIM};
use crate::expert::{Expert, ExpertConfig};
use crate::scene::MAIN_SIZE;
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
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            expert: ExpertConfig::default(),
            fps: 10,
            keep_failures: false,
            start: Start::Anywhere,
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

/// The writer's features: the camera at native size, state and action.
pub fn writer_config(fps: u32) -> WriterConfig {
    let names = |n: &[&str]| Some(n.iter().map(|s| (*s).to_owned()).collect());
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
                dim: STATE_DIM,
                names: names(&["x", "y", "z", "gripper"]),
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
    let mut writer = DatasetWriter::create(out_dir, writer_config(cfg.fps))?;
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
            for (t, (obs, action)) in steps.into_iter().enumerate() {
                let line = json!({
                    "episode_index": ep,
                    "frame_index": t,
                    "camera": MAIN_CAMERA,
                    "box": obs.task_box.to_f32(),
                    "tight_box": obs.tight_box.to_f32(),
                });
                boxes.push_str(&line.to_string());
                boxes.push('\n');
                writer.add_frame(Frame {
                    images: BTreeMap::from([(MAIN_CAMERA.to_owned(), obs.image)]),
                    vectors: BTreeMap::from([
                        (STATE_KEY.to_owned(), obs.state.to_vec()),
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
