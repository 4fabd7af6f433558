//! The whole plan as a table (`atvla train --print-schedule`): each phase on the global step
//! axis with its batch, rate, trainable groups, objective and crop input, and a curriculum
//! phase's α / `p_drop` milestones.

use serde::Serialize;

use super::crop_schedule::percent;
use super::{CropInput, Objectives};
use crate::config::{ScheduleConfig, TrainConfig, TrainableConfig};

/// α and `p_drop` at one progress point of a curriculum phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Milestone {
    pub progress: f64,
    /// The global step (over the whole curriculum) at this progress.
    pub step: u64,
    pub alpha: f64,
    pub p_drop: f64,
}

/// One phase of the plan, placed on the global step axis.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanRow {
    pub stage: String,
    pub phase: String,
    /// Global steps `[start, end)`.
    pub start: u64,
    pub end: u64,
    pub batch_size: usize,
    pub accumulation: usize,
    pub schedule: ScheduleConfig,
    pub trainable: Vec<String>,
    pub objectives: Objectives,
    pub crop: CropInput,
    /// For a crop curriculum: α and `p_drop` at [`CropCurriculum::milestones`](super::crop_schedule::CropCurriculum::milestones).
    pub milestones: Vec<Milestone>,
}

/// The trainable groups of `t`, by the names of `crate::select` (plus `box_head`).
pub fn trainable_groups(t: &TrainableConfig) -> Vec<String> {
    let mut g = Vec::new();
    if let Some(l) = &t.lora {
        let towers: Vec<&str> = [
            (l.siglip, "siglip"),
            (l.gemma, "gemma"),
            (l.expert, "expert"),
        ]
        .into_iter()
        .filter_map(|(on, n)| on.then_some(n))
        .collect();
        g.push(format!(
            "lora(r{}, α{}: {})",
            l.rank,
            l.alpha,
            towers.join("+")
        ));
    }
    if t.registers {
        g.push("registers".into());
    }
    if t.last_siglip_blocks > 0 {
        g.push(format!("siglip_blocks(last {})", t.last_siglip_blocks));
    }
    for (on, name) in [
        (t.projector, "projector"),
        (t.action_head, "action_head"),
        (t.crop_pos_mlp, "crop_pos_mlp"),
        (t.box_head, "box_head"),
        (t.full, "full"),
    ] {
        if on {
            g.push(name.into());
        }
    }
    g
}

fn describe_schedule(s: &ScheduleConfig) -> String {
    match *s {
        ScheduleConfig::Constant { lr } => format!("constant {lr:e}"),
        ScheduleConfig::WarmupCosine {
            peak_lr,
            decay_lr,
            warmup_steps,
            decay_steps,
        } => format!(
            "warmup_cosine {peak_lr:e}→{decay_lr:e} (warm-up {warmup_steps}, decay {decay_steps})"
        ),
    }
}

fn describe_objectives(o: &Objectives) -> String {
    let mut s = "L_π0".to_string();
    if o.lambda_cp > 0.0 {
        s += &format!(" + {}·L_cp", o.lambda_cp);
    }
    if o.lambda_ag > 0.0 {
        s += &format!(" + {}·L_ag", o.lambda_ag);
    }
    if o.lambda_ag_crop > 0.0 {
        s += &format!(" + {}·L_ag(crop)", o.lambda_ag_crop);
    }
    s
}

/// The plan of a single `--config` run, as one row.
pub fn plan_of_run(cfg: &TrainConfig) -> Vec<PlanRow> {
    vec![PlanRow {
        stage: "run".into(),
        phase: "-".into(),
        start: 0,
        end: cfg.steps,
        batch_size: cfg.batch_size,
        accumulation: cfg.accumulation,
        schedule: cfg.schedule.clone(),
        trainable: trainable_groups(&cfg.trainable),
        objectives: Objectives {
            lambda_cp: 0.0,
            lambda_ag: 0.0,
            lambda_ag_crop: 0.0,
        },
        crop: CropInput::None,
        milestones: Vec::new(),
    }]
}

/// The plan as a text table, then each curriculum phase's α / `p_drop` milestones, then the
/// total.
pub fn render_plan(rows: &[PlanRow]) -> String {
    let header = [
        "stage",
        "phase",
        "global steps",
        "steps",
        "batch",
        "lr",
        "trainable",
        "objective",
        "crop input",
    ];
    let cells: Vec<[String; 9]> = rows
        .iter()
        .map(|r| {
            let batch = if r.accumulation > 1 {
                format!("{}×{}", r.batch_size, r.accumulation)
            } else {
                r.batch_size.to_string()
            };
            [
                r.stage.clone(),
                r.phase.clone(),
                format!("{}–{}", r.start, r.end),
                (r.end - r.start).to_string(),
                batch,
                describe_schedule(&r.schedule),
                r.trainable.join(" + "),
                describe_objectives(&r.objectives),
                r.crop.describe(),
            ]
        })
        .collect();
    let mut width = header.map(|h| h.chars().count());
    for row in &cells {
        for (w, c) in width.iter_mut().zip(row) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |row: &[String]| -> String {
        let mut s = String::new();
        for (i, (c, w)) in row.iter().zip(width).enumerate() {
            s += c;
            if i + 1 < row.len() {
                s += &" ".repeat(w - c.chars().count() + 2);
            }
        }
        s.trim_end().to_string() + "\n"
    };
    let mut out = line(&header.map(String::from));
    for row in &cells {
        out += &line(row);
    }
    for r in rows.iter().filter(|r| !r.milestones.is_empty()) {
        out += &format!(
            "\n{}.{} crop curriculum (eq. crop-curriculum):\n",
            r.stage, r.phase
        );
        out += "  progress  global step  α     p_drop\n";
        for m in &r.milestones {
            out += &format!(
                "  {:<8}  {:<11}  {:<4}  {}\n",
                format!("{} %", percent(m.progress)),
                m.step,
                m.alpha,
                m.p_drop
            );
        }
    }
    let total: u64 = rows.iter().map(|r| r.end - r.start).sum();
    out += &format!("\ntotal: {total} steps in {} phase(s)\n", rows.len());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_plan_is_one_row() {
        let cfg = TrainConfig::preset("paper-lora").unwrap();
        let rows = plan_of_run(&cfg);
        assert_eq!(rows.len(), 1);
        assert_eq!((rows[0].start, rows[0].end), (0, 30_000));
        let text = render_plan(&rows);
        assert!(text.contains("constant 1e-4"), "{text}");
        assert!(text.contains("total: 30000 steps in 1 phase(s)"), "{text}");
    }
}
