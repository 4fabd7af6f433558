//! `atvla demo`: the closed-loop report of the demo models (`demo/models`, written by `atvla
//! demo train`): each of the paper's four variants on the same held-out tabletop seeds through
//! [`crate::sim`] (the path `atvla serve` runs), the scripted expert as the reference, and
//! OUT/report.md with its pictures — success with 95 % intervals, U against τ, where the AtVLA
//! policy looks and what it crops, and the vision tower's patch-norm maps without and with
//! registers.
//!
//! - [`manifest`]: what `atvla demo train` wrote beside the models;
//! - [`rows`]: the rows (model, gate, crop) and their evaluation;
//! - [`paired`]: the paired tests between rows and the tables;
//! - [`look`], [`charts`]: the pictures;
//! - [`sweep`]: the closed-loop τ sweep beside a random gate;
//! - [`probes`]: what the vision tokens hold (linear probes);
//! - [`markdown`]: `report.md` and its verdict.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use atvla::data::image::{crop_and_resize, overlay_saliency, resize_with_pad, to_png, ImageF32};
use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};
use atvla::model::Pi0Model;
use atvla::policy::atvla::{AtvlaPolicy, PolicyConfig};
use atvla::policy::gate::Gate;
use atvla::policy::open::Overrides;
use atvla::Pi0Config;
use atvla_sim::env::Env;
use atvla_sim::expert::ExpertConfig;
use atvla_train::plot::{label, line, put, text, AXIS, BG, GRID};
use atvla_types::{Mode, Observation, PixelBox, RgbImage};
use candle_core::{DType, Device, Tensor};
use image::Rgb;
use serde::{Deserialize, Serialize};

use crate::closed_loop::{evaluate, CropSource, Episode, ExpertController, LoopConfig, Summary};
use crate::error::{fail, Context, Error, Result};
use crate::probe::probe_r2;
use crate::sim::SimEval;

pub mod charts;
pub mod look;
pub mod manifest;
pub mod markdown;
pub mod paired;
pub mod probes;
pub mod rows;
pub mod sweep;

use look::{decisive_frame, Looked};
use manifest::read_json;
use paired::{table, tests_table, Test};
use probes::probe_line;
use rows::Row;

pub use manifest::{Manifest, ModelEntry};
pub use probes::{Probe, ProbeFrame, MIN_PROBE_FRAMES, PROBE_FRAMES};

/// The ground-truth box in saliency.png.
const GREEN: [u8; 3] = [40, 220, 40];
/// Filmstrips written per variant.
const FILMSTRIPS: usize = 3;

/// What to report on and where.
#[derive(Debug, Clone)]
pub struct ReportConfig {
    /// The models' directory (manifest.json + one policy directory per variant).
    pub models: PathBuf,
    /// Report directory: report.md, PNGs, `eval/<row>/`.
    pub out: PathBuf,
    /// Episodes per row (default: the manifest's).
    pub episodes: Option<u64>,
    /// First held-out seed (default: the manifest's); every row runs the same seeds.
    pub seed_start: Option<u64>,
    /// Frames the linear probes read (one decisive frame per seed from the first held-out
    /// seed); fewer than [`MIN_PROBE_FRAMES`] leaves the probes out of the report.
    pub probe_frames: u64,
    pub progress: bool,
}

impl ReportConfig {
    /// The report of `models` into `out` with the manifest's episodes and seeds.
    pub fn new(models: PathBuf, out: PathBuf) -> Self {
        Self {
            models,
            out,
            episodes: None,
            seed_start: None,
            probe_frames: PROBE_FRAMES,
            progress: true,
        }
    }
}

/// What [`write()`] wrote: the report and the tables it holds, for the terminal.
#[derive(Debug, Clone)]
pub struct Written {
    pub report: PathBuf,
    /// The success table and the paired tests, in Markdown.
    pub tables: String,
}

/// Evaluates every row of `c`'s models on the same seeds and writes the report into `c.out`.
pub fn write(c: &ReportConfig) -> Result<Written> {
    let m = manifest::read(&c.models)?;
    let episodes = c.episodes.unwrap_or(m.eval_episodes);
    let seed_start = c.seed_start.unwrap_or(m.eval_seed_start);
    if episodes == 0 {
        fail!("--episodes must be at least 1");
    }
    crate::error::create_dir(&c.out)?;
    let seeds: Vec<u64> = (seed_start..seed_start + episodes).collect();
    let tau = m.entry(Mode::Atvla).and_then(|e| e.tau);
    let mut rows = rows::evaluate_rows(c, &m, &seeds, tau)?;
    let sweep = sweep::sweep(c, &m, &rows, &seeds)?;
    rows.push(rows::expert_row(&seeds)?);
    let tests = paired::paired_tests(&rows);
    let pics = pictures(c, &m, &rows, tau, &seeds)?;
    if !sweep.is_empty() {
        sweep::sweep_chart(&sweep, &rows, &c.out.join("tau_sweep.png"))?;
    }
    let looks = match m.entry(Mode::Atvla) {
        Some(e) => seeds
            .iter()
            .take(3)
            .map(|&seed| look::look_once(&c.models.join(&e.dir), seed, &c.out))
            .collect::<Result<Vec<_>>>()?,
        None => Vec::new(),
    };
    let probe_seeds: Vec<u64> = (seed_start..seed_start + c.probe_frames).collect();
    let probes = probes::probe_rows(&m, &c.models, &probe_seeds, ProbeFrame::Decisive)?;
    let calibration = markdown::read_calibration(&c.models);
    let cal_png = c.models.join("calibration/u_vs_delta_e.png");
    if cal_png.is_file() {
        let to = c.out.join("calibration_u_vs_delta_e.png");
        std::fs::copy(&cal_png, &to).map_err(|e| Error::io(&to, e))?;
    }
    let md = markdown::markdown(&markdown::Report {
        m: &m,
        rows: &rows,
        tests: &tests,
        sweep: &sweep,
        tau,
        us: &pics.us,
        register_rows: &pics.register_rows,
        looks: &looks,
        probes: &probes,
        probe_frames: c.probe_frames,
        calibration: calibration.as_ref(),
        models: &c.models,
        seed_start,
    });
    let report = c.out.join("report.md");
    crate::error::write(&report, &md)?;
    let js: BTreeMap<&str, &Summary> = rows.iter().map(|r| (r.key.as_str(), &r.summary)).collect();
    let summary = c.out.join("summary.json");
    let json = serde_json::to_vec_pretty(
        &serde_json::json!({"rows": js, "paired": tests, "tau_sweep": sweep}),
    )
    .map_err(|e| Error::file(&summary, e.to_string()))?;
    crate::error::write(&summary, json)?;
    Ok(Written {
        report,
        tables: paired::table(&rows)
            + &paired::tests_table(&tests)
            + &if sweep.is_empty() {
                String::new()
            } else {
                "\nτ sweep (closed loop): the U gate against a random gate at its trigger rate\n"
                    .to_string()
                    + &sweep::sweep_table(&sweep)
            },
    })
}

/// The charts and maps of the report.
fn pictures(
    c: &ReportConfig,
    m: &Manifest,
    rows: &[rows::Row],
    tau: Option<f64>,
    seeds: &[u64],
) -> Result<Pictures> {
    charts::success_chart(rows, &c.out.join("success.png"))?;
    let at_tau = rows.iter().find(|r| r.key == "atvla");
    let us: Vec<f64> = at_tau.map(sweep::call_us).unwrap_or_default();
    if let (Some(t), Some(r)) = (tau, at_tau) {
        charts::histogram(&us, t, &c.out.join("uncertainty.png"))?;
        charts::u_vs_distance(&r.episodes, t, &c.out.join("u_vs_distance.png"))?;
    }
    if let (Some(p), Some(r)) = (m.entry(Mode::Pi0), m.entry(Mode::Registers)) {
        look::artifact_maps(
            &c.models.join(&p.dir),
            &c.models.join(&r.dir),
            seeds[0],
            &c.out.join("artifacts.png"),
        )?;
    }
    let with_registers: Vec<(Mode, PathBuf)> = [Mode::Registers, Mode::Atvla]
        .iter()
        .filter_map(|&v| m.entry(v).map(|e| (v, c.models.join(&e.dir))))
        .collect();
    let register_rows =
        look::register_maps(&with_registers, seeds[0], &c.out.join("registers.png"))?;
    Ok(Pictures { us, register_rows })
}

/// What [`pictures`] hands the markdown: the U_t of every call of the τ* row, and the variants
/// whose register maps registers.png holds (top to bottom).
struct Pictures {
    us: Vec<f64>,
    register_rows: Vec<Mode>,
}

/// The model of a policy directory and its tokenizer, on the CPU in f32 (the pictures and
/// probes read the vision tower alone).
fn load(dir: &Path) -> Result<(Pi0Model, PromptTokenizer)> {
    Ok(atvla::policy::open::model_and_tokenizer(
        dir,
        None,
        PromptStyle::OpenPi,
        DType::F32,
        &Device::Cpu,
    )?)
}
