//! `atvla dataset info|sample|show|boxes|stats`: LeRobot datasets on disk, read with
//! `atvla-dataset` exactly as lerobot 0.6.1 reads them.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use atvla_dataset::boxes::Boxes;
use atvla_dataset::stats::{lerobot_stats, lerobot_stats_json, norm_stats_json, openpi_norm_stats};
use atvla_dataset::{LeRobotDataset, SampleSpec};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(clap::Args)]
pub struct DatasetArgs {
    #[command(subcommand)]
    pub cmd: DatasetCmd,
}

#[derive(clap::Subcommand)]
pub enum DatasetCmd {
    /// Features, tasks, episodes and fps of a dataset.
    Info { dir: PathBuf },
    /// Normalisation statistics (openpi norm_stats.json or LeRobot stats.json).
    Stats(StatsArgs),
    /// Write sample I as LeRobot's `__getitem__` builds it with an H-step action chunk, as
    /// safetensors (tensor names: `atvla_dataset::export`; the task is in the metadata).
    Sample(SampleArgs),
    /// Draw frame T of episode E with its task-relevant box and the action chunk's first steps.
    Show(ShowArgs),
    /// Check a box sidecar against the dataset and count its boxes per camera.
    Boxes {
        dir: PathBuf,
        #[arg(long)]
        boxes: PathBuf,
    },
}

/// `atvla dataset sample`.
#[derive(clap::Args)]
pub struct SampleArgs {
    pub dir: PathBuf,
    #[arg(long)]
    pub index: usize,
    /// Action chunk length H (PI0: 50).
    #[arg(long, default_value_t = 50)]
    pub horizon: usize,
    #[arg(long, default_value = "action")]
    pub action_key: String,
    #[arg(long)]
    pub out: PathBuf,
}

/// `atvla dataset show`.
#[derive(clap::Args)]
pub struct ShowArgs {
    pub dir: PathBuf,
    #[arg(long)]
    pub episode: i64,
    #[arg(long)]
    pub frame: i64,
    #[arg(long)]
    pub out: PathBuf,
    /// Camera key (default: the first camera).
    #[arg(long)]
    pub camera: Option<String>,
    /// Box sidecar (JSON Lines; format: `atvla_dataset::boxes`).
    #[arg(long)]
    pub boxes: Option<PathBuf>,
    #[arg(long, default_value_t = 50)]
    pub horizon: usize,
    /// Action steps drawn under the frame.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    #[arg(long, default_value = "action")]
    pub action_key: String,
    /// Upscaling of the frame in the picture.
    #[arg(long, default_value_t = 4)]
    pub scale: usize,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum StatsFormat {
    /// openpi's norm_stats.json: every H-step action chunk counted (RunningStats).
    Openpi,
    /// LeRobot's meta/stats.json: per-frame, per-episode statistics aggregated.
    Lerobot,
}

#[derive(clap::Args)]
pub struct StatsArgs {
    pub dir: PathBuf,
    #[arg(long, value_enum)]
    pub format: StatsFormat,
    /// Action chunk length H for `openpi` (PI0 / openpi LIBERO: 50).
    #[arg(long, default_value_t = 50)]
    pub horizon: usize,
    #[arg(long, default_value = "observation.state")]
    pub state_key: String,
    #[arg(long, default_value = "action")]
    pub action_key: String,
    /// Output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `openpi` only: compute through this embodiment's transforms, as `atvla train` and
    /// openpi's `compute_norm_stats` do (state after the embodiment transform, actions after
    /// `DeltaActions`); keys from the detected key map. Without it: the raw dataset vectors.
    #[arg(long)]
    pub embodiment: Option<String>,
}

fn open(dir: &Path) -> Result<LeRobotDataset> {
    LeRobotDataset::open(dir).with_context(|| format!("opening dataset {}", dir.display()))
}

fn progress(total: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{msg} {bar:40} {pos}/{len} [{elapsed_precise} < {eta_precise}]",
    ) {
        pb.set_style(style);
    }
    pb.set_message(what.to_owned());
    pb
}

pub fn run(a: DatasetArgs) -> Result<()> {
    match a.cmd {
        DatasetCmd::Stats(s) => run_stats(s),
        DatasetCmd::Info { dir } => {
            print!("{}", atvla_dataset::summary::summary(&open(&dir)?));
            Ok(())
        }
        DatasetCmd::Sample(s) => sample(&s),
        DatasetCmd::Show(s) => show(&s),
        DatasetCmd::Boxes { dir, boxes } => check_boxes(&dir, &boxes),
    }
}

/// `atvla dataset sample`: sample I as safetensors.
fn sample(a: &SampleArgs) -> Result<()> {
    let ds = open(&a.dir)?;
    let s = ds.get(
        a.index,
        &SampleSpec::action_chunk(&a.action_key, a.horizon, ds.fps()),
    )?;
    let bytes = atvla_dataset::export::sample_to_safetensors(&s, &a.dir.display().to_string())?;
    std::fs::write(&a.out, bytes).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "sample {} (episode {}, frame {}, task {:?}) -> {}",
        a.index,
        s.episode_index,
        s.frame_index,
        s.task,
        a.out.display()
    );
    Ok(())
}

/// `atvla dataset show`: the frame with its box and the chunk's first steps, as a PNG, and the
/// same as text.
fn show(a: &ShowArgs) -> Result<()> {
    let ds = open(&a.dir)?;
    let (episode, frame) = (a.episode, a.frame);
    let ep = ds.episode(episode)?;
    if frame < 0 || frame >= ep.length as i64 {
        bail!(
            "episode {episode} has frames 0..{}; frame {frame} does not exist",
            ep.length
        );
    }
    let camera = match &a.camera {
        Some(c) => c.clone(),
        None => ds
            .info
            .camera_keys()
            .into_iter()
            .next()
            .context("the dataset has no camera")?,
    };
    let boxes = a.boxes.as_ref().map(|p| Boxes::read(p, &ds)).transpose()?;
    let action_key = &a.action_key;
    let s = ds.get(
        (ep.from + frame) as usize,
        &SampleSpec::action_chunk(action_key, a.horizon, ds.fps()),
    )?;
    let img = s
        .images
        .get(&camera)
        .and_then(|v| v.first())
        .with_context(|| format!("`{camera}` is not a camera of the dataset"))?;
    let bbox = boxes.as_ref().and_then(|b| b.get(episode, frame, &camera));
    let chunk = s
        .values
        .get(action_key)
        .with_context(|| format!("`{action_key}` is not a numeric feature of the dataset"))?;
    let dim = chunk.shape.last().copied().unwrap_or(0);
    let n = a.steps.min(chunk.shape.first().copied().unwrap_or(0));
    let pad = s
        .pads
        .get(&format!("{action_key}_is_pad"))
        .context("no padding mask for the action chunk")?;
    let pic = atvla_dataset::render::render_sample(
        img,
        bbox,
        &chunk.data[..n * dim],
        dim,
        &pad[..n],
        a.scale,
    );
    image::RgbImage::from_raw(pic.width as u32, pic.height as u32, pic.data)
        .context("rendered picture size")?
        .save(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "episode {episode} frame {frame} (row {}) camera {camera}: task {:?}",
        s.index, s.task
    );
    match bbox {
        Some(b) => println!(
            "box [x0, y0, x1, y1] = {b:?} (pixels of the {}x{} image)",
            img.width, img.height
        ),
        None => println!("no box"),
    }
    print_chunk(&chunk.data, dim, pad, n);
    println!("-> {}", a.out.display());
    Ok(())
}

/// The first `n` steps of an action chunk, padded steps marked.
fn print_chunk(data: &[f32], dim: usize, pad: &[bool], n: usize) {
    for (t, (step, padded)) in data.chunks_exact(dim.max(1)).zip(pad).take(n).enumerate() {
        let row: Vec<String> = step.iter().map(|v| format!("{v:+.4}")).collect();
        println!(
            "  action[{t}] {}{}",
            row.join(" "),
            if *padded { "  (pad)" } else { "" }
        );
    }
}

/// `atvla dataset boxes`: a sidecar read against the dataset, its boxes counted per camera.
fn check_boxes(dir: &Path, boxes: &Path) -> Result<()> {
    let ds = open(dir)?;
    let b = Boxes::read(boxes, &ds)?;
    let mut per: std::collections::BTreeMap<&str, usize> = Default::default();
    for k in b.boxes.keys() {
        *per.entry(k.camera.as_str()).or_default() += 1;
    }
    println!(
        "{}: {} boxes, all inside their frames",
        boxes.display(),
        b.boxes.len()
    );
    for (c, n) in per {
        println!("  {c}: {n}");
    }
    Ok(())
}

pub fn run_stats(a: StatsArgs) -> Result<()> {
    let ds = open(&a.dir)?;
    let json = match a.format {
        StatsFormat::Openpi if a.embodiment.is_some() => {
            let name = a.embodiment.as_deref().unwrap_or_default();
            let emb = atvla_embodiment::Embodiment::load(name)?;
            let data = atvla_train::config::DataConfig {
                embodiment: name.to_owned(),
                ..atvla_train::TrainConfig::preset("paper-lora")?.data
            };
            let map = atvla_train::data::key_map(&data, &ds)?;
            let mut model = atvla::Pi0Config::pi0();
            model.action_horizon = a.horizon;
            let layout = atvla_train::data::Layout::new(&ds, &map, &emb, &model)?;
            let rows: Vec<usize> = (0..ds.len()).collect();
            let st = atvla_train::data::norm_stats(&ds, &layout, &emb, &rows)?;
            serde_json::json!({ "norm_stats": st })
        }
        StatsFormat::Openpi => {
            let pb = progress(ds.len(), "samples");
            let st =
                openpi_norm_stats(&ds, &a.state_key, &a.action_key, a.horizon, &mut |d, _| {
                    pb.set_position(d as u64)
                })?;
            pb.finish_and_clear();
            norm_stats_json(&st)
        }
        StatsFormat::Lerobot => {
            let pb = progress(ds.episodes.len(), "episodes");
            let st = lerobot_stats(&ds, &mut |d, _| pb.set_position(d as u64))?;
            pb.finish_and_clear();
            lerobot_stats_json(&ds, &st)
        }
    };
    let text = serde_json::to_string_pretty(&json)?;
    match a.out {
        Some(p) => std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?,
        None => println!("{text}"),
    }
    Ok(())
}
