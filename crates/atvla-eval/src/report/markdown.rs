//! `report.md`: the tables, the pictures, the calibration's evidence and the verdict.

use super::*;

/// `models/calibration/calibration.json`, when `atvla demo train` copied it there.
pub(crate) fn read_calibration(models: &Path) -> Option<serde_json::Value> {
    read_json(&models.join("calibration/calibration.json")).ok()
}

pub(crate) struct Report<'a> {
    pub(crate) m: &'a Manifest,
    pub(crate) rows: &'a [Row],
    pub(crate) tests: &'a [Test],
    pub(crate) sweep: &'a [sweep::SweepPoint],
    pub(crate) tau: Option<f64>,
    pub(crate) us: &'a [f64],
    /// The variants registers.png holds, top to bottom.
    pub(crate) register_rows: &'a [Mode],
    pub(crate) looks: &'a [Looked],
    pub(crate) probes: &'a [Probe],
    pub(crate) probe_frames: u64,
    pub(crate) calibration: Option<&'a serde_json::Value>,
    pub(crate) models: &'a Path,
    pub(crate) seed_start: u64,
}

pub(crate) fn markdown(r: &Report) -> String {
    let mut s = header(r);
    s += &verdict(r);
    s += &sweep_section(r);
    s += &uncertainty_section(r);
    if let Some(c) = r.calibration {
        s += &calibration_section(c);
    }
    s += &looks_section(r.looks);
    s += &probes_section(r);
    s += &maps_and_episodes(r.register_rows);
    s
}

/// The title, what the models are, the success table and the paired tests.
fn header(r: &Report) -> String {
    let m = r.m;
    let n = r.rows.first().map_or(0, |x| x.summary.episodes as u64);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# AtVLA on the embedded tabletop: press the button on the red plate\n"
    );
    let _ = writeln!(
        s,
        "Models: `{}` ({} setting, seed {}; reproduced by `{}`). {} expert demonstrations; a \
         {}-parameter π0 of the published structure (`Pi0Config::demo`) trained from scratch \
         for {} updates, then each variant post-trained by the AtVLA curriculum with what it \
         lacks removed. Closed loop on held-out seeds {}..{} (the same seeds, paired, for every \
         row), replanning every h = 5 actions, through the policy path `atvla serve` runs. \
         Task, expectations and refutation criteria: docs/demo.md (written before training).\n",
        r.models.display(),
        m.setting,
        m.seed,
        m.command,
        m.demos,
        approx_params(&m.model),
        m.pretrain_steps,
        r.seed_start,
        r.seed_start + n,
    );
    if let Some(note) = &m.note {
        let _ = writeln!(s, "**These models:** {note}\n");
    }
    s += &table(r.rows);
    let _ = writeln!(
        s,
        "\nSuccess: a press within {} px (at 448) of the {}-px button ({} px at the policy's 224 \
         input). Reach: the episode ends with the effector over the red plate (coarse \
         localisation). Aim slope: the least-squares slope of where an episode ended on where \
         the button is, both from the red plate's centre, over the episodes that reached the \
         plate (1: it follows the button; 0: it aims at the centre whatever the button, as a \
         policy blind to the button does). Trigger rate: calls whose gate fired. Crop hit: refined calls whose crop \
         contains the button. Cost: policy wall time per environment step against π0's, on this \
         machine (±0.15 run to run). τ* = {}.\n",
        atvla_sim::scene::SUCCESS_RADIUS_PX,
        atvla_sim::scene::BUTTON_SIZE_PX,
        atvla_sim::scene::BUTTON_SIZE_PX / 2.0,
        r.tau.map_or("-".into(), label)
    );
    let _ = writeln!(s, "![success](success.png)\n");
    let _ = writeln!(s, "## Paired tests\n");
    s += &tests_table(r.tests);
    s
}

/// The closed-loop τ sweep: U gate against a random gate at the same trigger rates.
fn sweep_section(r: &Report) -> String {
    let mut s = String::new();
    if r.sweep.is_empty() {
        return s;
    }
    let _ = writeln!(
        s,
        "\n## τ sweep (closed loop)\n\nAtVLA with τ set so that {} of the gate-never row's \
         calls lie above it (τ\\* is chosen for the expected benefit instead and may fire on \
         none), each beside a random gate at the trigger rate that row reached, on the same \
         seeds: is U better than chance at choosing *when* to refine, at the trigger rates the \
         design names? Fired over the plate: the share of a row's fired calls made with the \
         effector over the red plate, where the crop can decide the press. Both curves run \
         from the gate-never row (rate 0) to the forced row (rate 1).\n",
        sweep::SWEEP_FIRE_SHARES
            .iter()
            .map(|f| format!("{:.0} %", f * 100.0))
            .collect::<Vec<_>>()
            .join(", ")
    );
    s += &sweep::sweep_table(r.sweep);
    let better = r
        .sweep
        .iter()
        .filter_map(|p| p.paired.as_ref().map(|t| (p, t)))
        .filter(|(_, t)| t.p_value <= 0.05)
        .map(|(p, t)| {
            format!(
                "{:.2} ({})",
                p.gate.trigger_rate,
                if t.difference > 0.0 {
                    "U better"
                } else {
                    "U worse"
                }
            )
        })
        .collect::<Vec<_>>();
    let _ = writeln!(
        s,
        "\n{}\n\n![tau sweep](tau_sweep.png)\n",
        if better.is_empty() {
            "At no τ of the sweep does the U gate differ from the random gate at its rate \
             (exact McNemar p > 0.05 at each)."
                .to_string()
        } else {
            format!(
                "The U gate differs from the random gate (exact McNemar p ≤ 0.05) at trigger \
                 rate {}.",
                better.join(", ")
            )
        }
    );
    s
}

/// U_t of the τ* row's calls against τ*, with the two charts.
fn uncertainty_section(r: &Report) -> String {
    let mut s = String::new();
    if let Some(t) = r.tau {
        let above = r.us.iter().filter(|&&u| u > t).count();
        let _ = writeln!(
            s,
            "\n## Uncertainty in closed loop\n\n{} calls of the τ* row, {} above τ* = {}.\n\n\
             ![U histogram](uncertainty.png)\n\n![U against distance](u_vs_distance.png)\n",
            r.us.len(),
            above,
            label(t)
        );
    }
    s
}

/// The decisive frames: saliency, the window chosen, b^gt, the crop.
fn looks_section(looks: &[Looked]) -> String {
    let mut s = String::new();
    if !looks.is_empty() {
        let _ = writeln!(
            s,
            "## Where the AtVLA policy looks\n\nThe frame of each episode where the scripted \
             expert hovers over the plate's centre (the decisive one), refinement forced: the \
             rollout saliency over the 448 frame with the window the search chose (white) and \
             b^gt (green); the crop as re-encoded at 224; the same region of the 224 base view \
             the policy otherwise sees, enlarged alike.\n"
        );
        for l in looks {
            let _ = writeln!(
                s,
                "- seed {} (step {}): U_t = {}, window {}, b^gt [{:.0}, {:.0}, {:.0}, {:.0}], \
                 button in the crop: {}{}\n\n  ![look](look_seed{}.png)\n",
                l.seed,
                l.step,
                l.u.map_or("-".into(), label),
                l.box_original.map_or("none".into(), |b| format!(
                    "[{:.0}, {:.0}, {:.0}, {:.0}]",
                    b.x1, b.y1, b.x2, b.y2
                )),
                l.target.x1,
                l.target.y1,
                l.target.x2,
                l.target.y2,
                l.button_in_crop.map_or("-".into(), |h| h.to_string()),
                l.invalid
                    .as_ref()
                    .map_or(String::new(), |r| format!("; invalid rollout: {r}")),
                l.seed
            );
        }
    }
    s
}

/// The linear probes' table, or why they did not run.
fn probes_section(r: &Report) -> String {
    let mut s = String::new();
    if !r.probes.is_empty() {
        let _ = writeln!(
            s,
            "## What the vision tokens hold (linear probes)\n\nRidge probes on standardised \
             features (λ chosen by 5-fold cross-validation) fitted on the decisive frame (the expert hovering over the plate's centre) of 70 % of \
             {} held-out seeds and scored (R², mean over x and y; 0 is the mean's, 1 \
             perfect) on the other 30 %: the red plate's position and the button's offset from \
             the plate's centre, from the 224 base view and from b^gt's crop re-encoded at 224 \
             (the oracle row's crop; centred on the plate, so its position is not asked). The \
             pixel row is what the crop holds before any tower.\n\n\
             | model | features | dims | R² plate position | R² button offset |\n|---|---|---:|---:|---:|",
            r.probe_frames
        );
        for p in r.probes {
            let _ = writeln!(s, "{}", probe_line(p));
        }
        s.push('\n');
    } else if r.probe_frames < MIN_PROBE_FRAMES {
        let _ = writeln!(
            s,
            "## What the vision tokens hold (linear probes)\n\nNot run: {} probe frames \
             (`--probe-frames`), fewer than the {MIN_PROBE_FRAMES} a 70 / 30 split needs.\n",
            r.probe_frames
        );
    }
    s
}

/// The patch-norm and register maps (`register_rows`: the models registers.png holds), and
/// where the episodes are.
fn maps_and_episodes(register_rows: &[Mode]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "## Patch norms without and with registers\n\nThe norm of every patch token before \
         SigLIP's final LayerNorm on the same frame, each map scaled to its own range: π0 \
         (left), π0 + registers (right). High-norm outliers are the artefacts registers are \
         meant to absorb.\n\n![artifacts](artifacts.png)\n"
    );
    if register_rows.is_empty() {
        let _ = writeln!(
            s,
            "No model of this report has registers: no register maps.\n"
        );
    } else {
        let names: Vec<&str> = register_rows.iter().map(|v| v.name()).collect();
        let _ = writeln!(
            s,
            "Where each of the registers looks in the last SigLIP block (its attention over the \
             patches, each map scaled to its own range), one row per model with registers \
             (top to bottom: {}), after training:\n\n![registers](registers.png)\n",
            names.join(", ")
        );
    }
    let _ = writeln!(
        s,
        "## Episodes\n\n`eval/<row>/`: summary.json, episodes.jsonl (every call's U_t, gate, \
         crop box, whether it holds the button, distance to the plate, time) and filmstrips of \
         the first {FILMSTRIPS} episodes (the frames each call saw, the crop box drawn when \
         refinement fired). `atvla eval sim` reproduces any row on other seeds \
         (`--seed-start`, `--episodes`; `--mode`, `--tau`, `--force-refine`, `--random-gate`, \
         `--crop`)."
    );
    s
}

/// The offline evidence `atvla calibrate` measured on the held-out demonstration episodes.
pub(crate) fn calibration_section(c: &serde_json::Value) -> String {
    let mut s =
        String::from("\n## Offline evidence (held-out demonstrations, `atvla calibrate`)\n\n");
    let f = |k: &str| c[k].as_f64().map_or("-".into(), |v| format!("{v:.4}"));
    let _ = writeln!(
        s,
        "{} held-out frames, refinement forced on each: mean e_base (K-mean) {}, e_crop {}, Δe \
         {}; τ* = {} (trigger rate {} under the 30 % budget, expected benefit {}).\n",
        c["samples"].as_u64().unwrap_or(0),
        f("mean_e_base"),
        f("mean_e_crop"),
        f("mean_delta_e"),
        f("tau"),
        f("trigger_rate"),
        f("expected_benefit"),
    );
    let ev = &c["gate_evidence"];
    let a = |k: &str| ev[k].as_f64().map_or("-".into(), |v| format!("{v:.3}"));
    let _ = writeln!(
        s,
        "AUROC of U_t for Δe > 0: {} (K-mean vs refined, as the gate decides), {} (one sample \
         vs the refined sample, like for like); 0.5 is chance.\n\n\
         | U decile | U range | frames | Δe as the gate decides [95 % CI] | Δe like for like [95 % CI] |\n|---:|---|---:|---|---|",
        a("auroc_gate"),
        a("auroc_one")
    );
    let ci = |v: &serde_json::Value| match (v[0].as_f64(), v[1].as_f64()) {
        (Some(lo), Some(hi)) => format!("[{lo:+.3}, {hi:+.3}]"),
        _ => "-".into(),
    };
    for (i, d) in ev["deciles"].as_array().into_iter().flatten().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {:.3}–{:.3} | {} | {:+.3} {} | {} {} |",
            i + 1,
            d["u_lo"].as_f64().unwrap_or(f64::NAN),
            d["u_hi"].as_f64().unwrap_or(f64::NAN),
            d["samples"].as_u64().unwrap_or(0),
            d["delta_e_gate"].as_f64().unwrap_or(f64::NAN),
            ci(&d["delta_e_gate_ci95"]),
            d["delta_e_one"]
                .as_f64()
                .map_or("-".into(), |v| format!("{v:+.3}")),
            ci(&d["delta_e_one_ci95"]),
        );
    }
    let _ = writeln!(
        s,
        "\nExpected benefit E[Δe·1(U > τ)] against the trigger rate, with a random gate at the \
         same rate:\n\n| trigger rate | U gate | random gate |\n|---:|---:|---:|"
    );
    for p in ev["benefit_curve"]
        .as_array()
        .into_iter()
        .flatten()
        .step_by(2)
    {
        let _ = writeln!(
            s,
            "| {:.2} | {:+.4} | {:+.4} |",
            p[0].as_f64().unwrap_or(f64::NAN),
            p[1].as_f64().unwrap_or(f64::NAN),
            p[2].as_f64().unwrap_or(f64::NAN)
        );
    }
    s += "\n![U against Δe](calibration_u_vs_delta_e.png)\n\n";
    s
}

pub(crate) fn approx_params(c: &Pi0Config) -> String {
    match atvla::model::pi0::param_shapes(c, &Device::Cpu) {
        Ok(shapes) => {
            let n: usize = shapes
                .iter()
                .map(|(_, s)| s.iter().product::<usize>())
                .sum();
            format!("{:.2} M", n as f64 / 1e6)
        }
        Err(_) => "?".into(),
    }
}

/// What the rows say against the refutation criteria of docs/demo.md, in words.
pub(crate) fn verdict(r: &Report) -> String {
    let mut s = String::from("\n");
    s += &base_and_oracle(r);
    s += &gate_comparisons(r);
    s += &conclusion(r);
    s
}

/// The row of `key`'s summary.
fn summary_of<'a>(r: &'a Report, key: &str) -> Option<&'a Summary> {
    r.rows.iter().find(|x| x.key == key).map(|x| &x.summary)
}

/// The paired test of row `a` against row `b`.
fn paired_test<'a>(r: &'a Report, a: &str, b: &str) -> Option<&'a Test> {
    let la = r.rows.iter().find(|x| x.key == a)?.label.clone();
    let lb = r.rows.iter().find(|x| x.key == b)?.label.clone();
    r.tests.iter().find(|t| t.a == la && t.b == lb)
}

/// Whether the base reached the plate, and whether the oracle crop's detail is usable.
fn base_and_oracle(r: &Report) -> String {
    let get = |k: &str| summary_of(r, k);
    let mut s = String::new();
    if let Some(p) = get("pi0") {
        if p.reach_rate < 0.9 {
            let _ = writeln!(
                s,
                "- **π0 ends over the red plate in {:.0} % of the episodes (< 90 %): the base did \
                 not learn the coarse part, so the rows below do not reach the precision question \
                 the task asks.**",
                100.0 * p.reach_rate
            );
        }
    }
    let disjoint = |x: &Summary, y: &Summary| {
        x.success_ci95.0 > y.success_ci95.1 || y.success_ci95.0 > x.success_ci95.1
    };
    if let (Some(o), Some(m4)) = (get("oracle"), get("pi0-mean4")) {
        let _ = writeln!(
            s,
            "- Oracle crop against π0 mean of 4: {:.2} vs {:.2}, 95 % intervals {}. {}",
            o.success_rate,
            m4.success_rate,
            if disjoint(o, m4) {
                "disjoint"
            } else {
                "overlapping"
            },
            if o.success_rate <= m4.success_rate {
                "The crop's detail is not usable at this scale: inconclusive, not a refutation."
            } else if disjoint(o, m4) {
                "Looking closer at the right place helps at this scale."
            } else {
                "Not resolved at this number of episodes."
            }
        );
    }
    s
}

/// AtVLA at τ* against the gate closed, π0's mean of 4 and the random gate.
fn gate_comparisons(r: &Report) -> String {
    let pair = |a: &str, b: &str| paired_test(r, a, b);
    let mut s = String::new();
    for (b, what) in [
        ("atvla-never", "the same policy with the gate closed"),
        ("pi0-mean4", "π0's mean of 4"),
        ("atvla-random", "a random gate at the same trigger rate"),
    ] {
        if let Some(t) = pair("atvla", b) {
            let p = &t.paired;
            let _ = writeln!(
                s,
                "- AtVLA at τ* against {what}: {:+.3} ({} vs {} discordant episodes, 95 % CI \
                 [{:+.3}, {:+.3}], exact McNemar p = {:.4}): {}.",
                p.difference,
                p.only_a,
                p.only_b,
                p.difference_ci95.0,
                p.difference_ci95.1,
                p.p_value,
                if p.p_value <= 0.05 && p.difference > 0.0 {
                    "better"
                } else if p.p_value <= 0.05 {
                    "worse"
                } else {
                    "no significant difference"
                }
            );
        }
    }
    s
}

/// The verdict against the refutation criteria of docs/demo.md.
fn conclusion(r: &Report) -> String {
    let get = |k: &str| summary_of(r, k);
    let pair = |a: &str, b: &str| paired_test(r, a, b);
    let mut s = String::new();
    let refuted_gate = pair("atvla", "atvla-never")
        .is_some_and(|t| !(t.paired.p_value <= 0.05 && t.paired.difference > 0.0));
    let refuted_u = pair("atvla", "atvla-random")
        .is_some_and(|t| !(t.paired.p_value <= 0.05 && t.paired.difference > 0.0));
    let reach = get("pi0").map(|p| p.reach_rate);
    let never_fired = get("atvla").is_some_and(|t| t.trigger_rate == 0.0);
    let _ = writeln!(
        s,
        "\nAgainst the criteria fixed before training: {}\n",
        match (refuted_gate, refuted_u) {
            _ if reach.is_some_and(|r| r < 0.9) => format!(
                "π0 ends over the plate in {:.0} % of the episodes, below the 90 % the test needs: \
                 the base did not learn the coarse part, so the gating claim is neither supported \
                 nor refuted here (the comparisons above are reported as measured).",
                100.0 * reach.unwrap_or(0.0)
            ),
            _ if never_fired => "the calibrated gate never fired in closed loop, so AtVLA at τ* \
                                 is its gate-closed policy: the gating claim is not supported \
                                 at this scale."
                .to_string(),
            (false, false) => "gated refinement beats the closed gate and the random gate: the \
                               gating claim holds at this scale."
                .to_string(),
            (true, _) => "AtVLA at τ* is not significantly better than with its gate closed: \
                          the gating claim is refuted at this scale."
                .to_string(),
            (false, true) => "AtVLA at τ* beats the closed gate, but U is not significantly \
                              better than a random gate at the same rate: the claim that U \
                              chooses when to look is refuted at this scale."
                .to_string(),
        }
    );
    if let Some(t) = get("atvla") {
        if !(0.15..=0.45).contains(&t.trigger_rate) {
            let _ = writeln!(
                s,
                "(The τ* row's closed-loop trigger rate, {:.2}, is outside the 15–45 % the \
                 design asks for.)\n",
                t.trigger_rate
            );
        }
    }
    s
}
