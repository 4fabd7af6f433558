//! The report's rows: which model, run how (the gate and the crop), and their episodes.

use super::*;

/// When a row's gate fires.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum RowGate {
    /// One chunk, no gate (modes pi0, registers) or every call (external-crop).
    Mode,
    /// K samples, their mean executed, never refined.
    Never,
    /// `U_t > τ*`.
    Tau,
    /// Every call.
    Always,
    /// At random, at the trigger rate the τ* row had in closed loop.
    RandomAtTauRate,
}

/// One row of the report: which model, run how.
pub(crate) struct RowSpec {
    pub(crate) key: &'static str,
    pub(crate) label: &'static str,
    pub(crate) variant: Mode,
    pub(crate) mode: Mode,
    pub(crate) gate: RowGate,
    pub(crate) crop: CropSource,
}

/// The rows, in the order they run (the random gate needs the τ* row's trigger rate).
pub(crate) fn row_specs() -> Vec<RowSpec> {
    let r = |key, label, variant, mode, gate, crop| RowSpec {
        key,
        label,
        variant,
        mode,
        gate,
        crop,
    };
    use CropSource::{Distractor, Policy};
    use Mode as M;
    use RowGate as G;
    vec![
        r("pi0", "π0 (1 sample)", M::Pi0, M::Pi0, G::Mode, Policy),
        r(
            "pi0-mean4",
            "π0, mean of K = 4",
            M::Pi0,
            M::Atvla,
            G::Never,
            Policy,
        ),
        r(
            "registers",
            "+ registers",
            M::Registers,
            M::Registers,
            G::Mode,
            Policy,
        ),
        r(
            "atvla-never",
            "AtVLA, gate never fires (mean of K = 4)",
            M::Atvla,
            M::Atvla,
            G::Never,
            Policy,
        ),
        r(
            "oracle",
            "π0 + cropping at the oracle box (every call)",
            M::ExternalCrop,
            M::ExternalCrop,
            G::Mode,
            Policy,
        ),
        r(
            "atvla-forced",
            "AtVLA forced (refine every call)",
            M::Atvla,
            M::Atvla,
            G::Always,
            Policy,
        ),
        r(
            "atvla",
            "**AtVLA at τ\\***",
            M::Atvla,
            M::Atvla,
            G::Tau,
            Policy,
        ),
        r(
            "atvla-random",
            "AtVLA, random gate at τ\\*'s trigger rate",
            M::Atvla,
            M::Atvla,
            G::RandomAtTauRate,
            Policy,
        ),
        r(
            "atvla-distractor",
            "AtVLA at τ\\*, crop moved onto a grey plate",
            M::Atvla,
            M::Atvla,
            G::Tau,
            Distractor,
        ),
    ]
}

/// One row of the success table.
pub(crate) struct Row {
    pub(crate) key: String,
    pub(crate) label: String,
    pub(crate) steps: Option<u64>,
    pub(crate) summary: Summary,
    pub(crate) episodes: Vec<Episode>,
}

impl Row {
    pub(crate) fn successes(&self) -> Vec<bool> {
        self.episodes.iter().map(|e| e.success).collect()
    }
}

/// Runs every row of [`row_specs`] whose model the manifest has, each on `seeds`, into
/// `OUT/eval/<row>/`. A row that needs τ* is left out when the AtVLA model has none.
pub(crate) fn evaluate_rows(
    c: &ReportConfig,
    m: &Manifest,
    seeds: &[u64],
    tau: Option<f64>,
) -> Result<Vec<Row>> {
    let mut rows: Vec<Row> = Vec::new();
    for spec in row_specs() {
        let Some(e) = m.entry(spec.variant) else {
            continue;
        };
        let mut overrides = Overrides::default();
        let mut random_gate = None;
        match spec.gate {
            RowGate::Mode => {}
            // A policy directory may carry its calibrated τ: this row must not use it.
            RowGate::Never => overrides.gate = Some(Gate::Never),
            RowGate::Always => overrides.gate = Some(Gate::Always),
            RowGate::Tau => match tau {
                Some(t) => overrides.gate = Some(Gate::Above(t)),
                None => continue,
            },
            RowGate::RandomAtTauRate => {
                let Some(r) = rows.iter().find(|r| r.key == "atvla") else {
                    continue;
                };
                random_gate = Some(r.summary.trigger_rate);
            }
        }
        let run = RowRun {
            key: spec.key.into(),
            label: spec.label.into(),
            mode: spec.mode,
            crop: spec.crop,
            overrides,
            random_gate,
            filmstrips: FILMSTRIPS,
        };
        rows.push(run.evaluate(c, e, seeds)?);
    }
    Ok(rows)
}

/// How one row runs: its model's policy directory in `mode`, with these settings replaced.
pub(crate) struct RowRun {
    pub(crate) key: String,
    pub(crate) label: String,
    pub(crate) mode: Mode,
    pub(crate) crop: CropSource,
    pub(crate) overrides: Overrides,
    pub(crate) random_gate: Option<f64>,
    pub(crate) filmstrips: usize,
}

impl RowRun {
    /// Runs the row on `seeds` with the model of `e`, into `OUT/eval/<key>/`.
    pub(crate) fn evaluate(self, c: &ReportConfig, e: &ModelEntry, seeds: &[u64]) -> Result<Row> {
        let mut eval = SimEval::new(
            c.models.join(&e.dir),
            c.out.join("eval").join(&self.key),
            self.mode,
        );
        eval.episodes = seeds.len() as u64;
        eval.seed_start = seeds[0];
        eval.crop = self.crop;
        eval.overrides = self.overrides;
        eval.random_gate = self.random_gate;
        eval.filmstrips = Some(self.filmstrips);
        eval.progress = c.progress;
        eval.log_provenance = false;
        tracing::info!("== {}: {}", self.key, self.label);
        let (episodes, summary) = crate::sim::evaluate_dir(&eval).with_context(|| {
            format!(
                "evaluating row {} ({})",
                self.key,
                eval.checkpoint.display()
            )
        })?;
        Ok(Row {
            key: self.key,
            label: self.label,
            steps: Some(e.curriculum_steps),
            summary,
            episodes,
        })
    }
}

/// The scripted expert on `seeds`: the loop's reference (privileged, reads the scene).
pub(crate) fn expert_row(seeds: &[u64]) -> Result<Row> {
    let mut expert = ExpertController::new(ExpertConfig::default());
    let cfg = LoopConfig {
        replan: 1,
        keep_frames: false,
        start: atvla_sim::Start::Anywhere,
    };
    let (episodes, summary) = evaluate(seeds, &cfg, &mut expert, &mut |_| {})?;
    Ok(Row {
        key: "expert".into(),
        label: "scripted expert (privileged)".into(),
        steps: None,
        summary,
        episodes,
    })
}
