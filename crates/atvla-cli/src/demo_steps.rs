//! The steps of `atvla demo train`, each an `atvla` command: the typed call that runs it in this
//! process (the report: the `atvla_eval::report` library), and the command line that redoes it
//! by hand (written to `OUT/commands.sh`). The two
//! are built side by side here, and a test parses every line back into the arguments the call
//! was given, so the script says exactly what ran.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use atvla_eval::report::ReportConfig;

use crate::demo::RecordArgs;
use crate::offline::{CalibrateArgs, OfflineArgs};
use crate::policy_load::PolicyArgs;
use crate::train::{StageArg, TrainArgs};
use crate::InitRandomArgs;

/// What a step runs.
#[derive(Debug)]
pub(crate) enum Call {
    Record(RecordArgs),
    Init(InitRandomArgs),
    Train(TrainArgs),
    Calibrate(CalibrateArgs),
    /// The report, a library call (`atvla_eval::report`) with the line of `atvla demo`.
    Report(ReportConfig),
}

/// One step: its name, its command line (without `atvla`) and its call.
#[derive(Debug)]
pub(crate) struct Step {
    pub what: String,
    pub line: Vec<String>,
    pub call: Call,
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn line(parts: &[&str]) -> Vec<String> {
    parts.iter().map(|p| p.to_string()).collect()
}

/// `atvla demo record --out DATA --episodes N --seed-start S`.
pub(crate) fn record(data: &Path, episodes: u64, seed_start: u64) -> Step {
    Step {
        what: "demonstrations".into(),
        line: line(&[
            "demo",
            "record",
            "--out",
            &s(data),
            "--episodes",
            &episodes.to_string(),
            "--seed-start",
            &seed_start.to_string(),
        ]),
        call: Call::Record(RecordArgs {
            out: data.to_path_buf(),
            episodes,
            seed_start,
            start: atvla_sim::Start::Anywhere,
            expert_noise: atvla_sim::ExpertConfig::default().noise_std,
            privileged_state: false,
            box_on: atvla_sim::record::BoxOn::Plate,
        }),
    }
}

/// `atvla dev init-random --preset demo --out BASE --seed S --init train`.
pub(crate) fn init(base: &Path, seed: u64) -> Step {
    Step {
        what: "initial model".into(),
        line: line(&[
            "dev",
            "init-random",
            "--preset",
            "demo",
            "--out",
            &s(base),
            "--seed",
            &seed.to_string(),
            "--init",
            "train",
        ]),
        call: Call::Init(InitRandomArgs::train_init("demo", base.to_path_buf(), seed)),
    }
}

/// `atvla train --config CONFIG --dataset DATA --checkpoint BASE --out RUN [--resume]`.
pub(crate) fn train(config: &Path, data: &Path, base: &Path, run: &Path, resume: bool) -> Step {
    let mut l = line(&[
        "train",
        "--config",
        &s(config),
        "--dataset",
        &s(data),
        "--checkpoint",
        &s(base),
        "--out",
        &s(run),
    ]);
    if resume {
        l.push("--resume".into());
    }
    Step {
        what: "π0 from scratch".into(),
        line: l,
        call: Call::Train(TrainArgs {
            config: Some(s(config)),
            dataset: Some(data.to_path_buf()),
            checkpoint: Some(base.to_path_buf()),
            out: Some(run.to_path_buf()),
            resume,
            ..TrainArgs::default()
        }),
    }
}

/// The paths of a curriculum run.
pub(crate) struct CurriculumRun<'a> {
    pub file: &'a Path,
    pub data: &'a Path,
    pub boxes: &'a Path,
    pub checkpoint: &'a Path,
    pub run: &'a Path,
}

/// `atvla train --curriculum FILE --stage all --dataset DATA --boxes BOXES --checkpoint CKPT
/// --out RUN [--resume]`.
pub(crate) fn curriculum(what: String, c: &CurriculumRun, resume: bool) -> Step {
    let mut l = line(&[
        "train",
        "--curriculum",
        &s(c.file),
        "--stage",
        "all",
        "--dataset",
        &s(c.data),
        "--boxes",
        &s(c.boxes),
        "--checkpoint",
        &s(c.checkpoint),
        "--out",
        &s(c.run),
    ]);
    if resume {
        l.push("--resume".into());
    }
    Step {
        what,
        line: l,
        call: Call::Train(TrainArgs {
            curriculum: Some(s(c.file)),
            stage: Some(StageArg::All),
            dataset: Some(c.data.to_path_buf()),
            boxes: Some(c.boxes.to_path_buf()),
            checkpoint: Some(c.checkpoint.to_path_buf()),
            out: Some(c.run.to_path_buf()),
            resume,
            ..TrainArgs::default()
        }),
    }
}

/// `atvla calibrate --checkpoint MODEL --dataset DATA --out OUT --seed S`.
pub(crate) fn calibrate(model: &Path, data: &Path, out: &Path, seed: u64) -> Step {
    Step {
        what: "calibration".into(),
        line: line(&[
            "calibrate",
            "--checkpoint",
            &s(model),
            "--dataset",
            &s(data),
            "--out",
            &s(out),
            "--seed",
            &seed.to_string(),
        ]),
        call: Call::Calibrate(CalibrateArgs {
            out: out.to_path_buf(),
            ..CalibrateArgs::new(OfflineArgs {
                seed,
                ..OfflineArgs::new(PolicyArgs::new(model.to_path_buf()), data.to_path_buf())
            })
        }),
    }
}

/// `atvla demo --models MODELS --out OUT [--probe-frames N]`.
pub(crate) fn report(models: &Path, out: &Path, probe_frames: Option<u64>) -> Step {
    let mut l = line(&["demo", "--models", &s(models), "--out", &s(out)]);
    let mut c = ReportConfig::new(models.to_path_buf(), out.to_path_buf());
    if let Some(n) = probe_frames {
        l.extend(["--probe-frames".to_string(), n.to_string()]);
        c.probe_frames = n;
    }
    Step {
        what: "report".into(),
        line: l,
        call: Call::Report(c),
    }
}

impl Step {
    /// Without progress bars (`--no-progress` on the line, the flag in the call).
    pub(crate) fn quiet(mut self, quiet: bool) -> Self {
        if !quiet {
            return self;
        }
        match &mut self.call {
            Call::Train(t) => t.no_progress = true,
            Call::Calibrate(c) => c.common.no_progress = true,
            Call::Report(c) => c.progress = false,
            Call::Record(_) | Call::Init(_) => return self,
        }
        self.line.push("--no-progress".into());
        self
    }
}

/// The steps of a run, executed in order and appended to `OUT/commands.sh`.
pub(crate) struct Steps {
    pub script: PathBuf,
    pub done: usize,
    pub total: usize,
}

impl Steps {
    /// Runs `step` in this process after writing its line to the script.
    pub(crate) fn run(&mut self, step: Step) -> Result<()> {
        self.done += 1;
        let l = shell_line(&step.line);
        eprintln!("== [{}/{}] {}: atvla {l}", self.done, self.total, step.what);
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.script)
            .with_context(|| format!("opening {}", self.script.display()))?;
        writeln!(f, "# {}\natvla {l}", step.what)?;
        let what = step.what;
        match step.call {
            Call::Record(a) => crate::demo::record(&a),
            Call::Init(a) => crate::init_random(a),
            Call::Train(a) => crate::train::run(a),
            Call::Calibrate(a) => crate::offline::calibrate(a),
            Call::Report(c) => crate::demo_report::print_report(&c),
        }
        .with_context(|| format!("demo step `{what}`"))
    }

    pub(crate) fn skip(&mut self, what: &str, why: &str) {
        self.done += 1;
        eprintln!("== [{}/{}] {what}: {why}", self.done, self.total);
    }
}

/// `args` as one shell line (arguments with spaces quoted).
pub(crate) fn shell_line(args: &[String]) -> String {
    args.iter()
        .map(|a| {
            if a.is_empty() || a.contains(|c: char| c.is_whitespace() || c == '\'') {
                format!("'{}'", a.replace('\'', r"'\''"))
            } else {
                a.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Cli, Cmd, DevCmd};
    use clap::Parser;

    /// The arguments `atvla LINE` parses to, as `Debug` text (the argument structs have no
    /// `PartialEq`; their `Debug` shows every field).
    fn parsed(line: &[String]) -> String {
        let cli = Cli::try_parse_from(std::iter::once("atvla".to_string()).chain(line.to_vec()))
            .unwrap_or_else(|e| panic!("atvla {}: {e}", line.join(" ")));
        match cli.cmd {
            Cmd::Demo(d) => match d.record_args() {
                Some(r) => format!("{r:?}"),
                None => format!("{:?}", d.report_config().expect("a demo report line")),
            },
            Cmd::Dev(DevCmd::InitRandom(a)) => format!("{a:?}"),
            Cmd::Train(a) => format!("{a:?}"),
            Cmd::Calibrate(a) => format!("{a:?}"),
            _ => panic!("not a demo step: {}", line.join(" ")),
        }
    }

    fn called(c: &Call) -> String {
        match c {
            Call::Record(a) => format!("{a:?}"),
            Call::Init(a) => format!("{a:?}"),
            Call::Train(a) => format!("{a:?}"),
            Call::Calibrate(a) => format!("{a:?}"),
            Call::Report(c) => format!("{c:?}"),
        }
    }

    #[test]
    fn each_line_parses_to_the_call_it_records() {
        let p = |x: &str| PathBuf::from(format!("/run dir/{x}"));
        let (data, base, run, cfg) = (p("data"), p("base"), p("pretrain"), p("configs/pre.json"));
        let boxes = data.join("boxes.jsonl");
        let c = CurriculumRun {
            file: &cfg,
            data: &data,
            boxes: &boxes,
            checkpoint: &base,
            run: &run,
        };
        for quiet in [false, true] {
            for resume in [false, true] {
                let steps = [
                    record(&data, 12, 3),
                    init(&base, 7),
                    train(&cfg, &data, &base, &run, resume),
                    curriculum("variant atvla".into(), &c, resume),
                    calibrate(&run, &data, &p("calibration"), 5),
                    report(&p("models"), &p("report"), None),
                    report(&p("models"), &p("report"), Some(40)),
                ];
                for st in steps.into_iter().map(|st| st.quiet(quiet)) {
                    assert_eq!(parsed(&st.line), called(&st.call), "{}", st.what);
                }
            }
        }
    }

    #[test]
    fn shell_lines_quote_what_needs_it() {
        let a = ["train", "--out", "a b", "it's"].map(String::from);
        assert_eq!(shell_line(&a), r"train --out 'a b' 'it'\''s'");
    }
}
