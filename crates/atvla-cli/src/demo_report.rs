//! `atvla demo` / `atvla demo report`: the flags of the closed-loop report of the demo models;
//! the report itself is `atvla_eval::report`.

use std::path::PathBuf;

use anyhow::Result;
use atvla_eval::report::{ReportConfig, PROBE_FRAMES};

/// The models `atvla demo` reports by default: the paper-length crop models
/// (scripts/demo/over-target/refine_50k.sh; `demo/models` holds `atvla demo train`'s).
pub(crate) const DEFAULT_MODELS: &str = "demo/models-50k";

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The models' directory (manifest.json + one policy directory per variant): demo/models-50k
    /// (the crop variants at the paper's 50 000 crop updates, from refine_50k.sh in
    /// scripts/demo/over-target) or demo/models (`atvla demo train --seed 0`).
    #[arg(long, default_value = DEFAULT_MODELS)]
    models: PathBuf,
    /// Report directory: report.md, PNGs, eval/ROW/.
    #[arg(long, default_value = "demo-report")]
    out: PathBuf,
    /// Episodes per row (default: the manifest's).
    #[arg(long)]
    episodes: Option<u64>,
    /// First held-out seed (default: the manifest's); every row runs the same seeds.
    #[arg(long)]
    seed_start: Option<u64>,
    /// Frames the linear probes read (one decisive frame per seed from the first held-out seed);
    /// fewer than 20 leaves the probes out of the report.
    #[arg(long, default_value_t = PROBE_FRAMES)]
    probe_frames: u64,
    /// No progress bars.
    #[arg(long)]
    no_progress: bool,
}

impl ReportArgs {
    pub fn config(&self) -> ReportConfig {
        ReportConfig {
            models: self.models.clone(),
            out: self.out.clone(),
            episodes: self.episodes,
            seed_start: self.seed_start,
            probe_frames: self.probe_frames,
            progress: !self.no_progress,
        }
    }
}

/// Writes the report and prints its tables.
pub fn run(a: ReportArgs) -> Result<()> {
    print_report(&a.config())
}

/// [`atvla_eval::report::write`], its tables on stdout.
pub fn print_report(c: &ReportConfig) -> Result<()> {
    let w = atvla_eval::report::write(c)?;
    print!("{}", w.tables);
    println!("wrote {}", w.report.display());
    Ok(())
}
