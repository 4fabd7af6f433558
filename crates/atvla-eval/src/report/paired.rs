//! The paired comparisons of rows on the same seeds (exact McNemar test, bootstrap interval of
//! the paired difference) and the tables they print as.

use super::*;

/// A paired comparison of two rows on the same seeds.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Test {
    pub(crate) a: String,
    pub(crate) b: String,
    pub(crate) question: &'static str,
    pub(crate) paired: crate::stats::Paired,
}

/// The comparisons the refutation criteria name (docs/demo.md), and the controls'.
pub(crate) fn paired_tests(rows: &[Row]) -> Vec<Test> {
    let pairs = [
        (
            "atvla",
            "atvla-never",
            "does gated refinement beat the same policy without it?",
        ),
        (
            "atvla",
            "pi0-mean4",
            "does it beat averaging K samples of π0?",
        ),
        (
            "atvla",
            "atvla-random",
            "is U better than chance at choosing when?",
        ),
        ("atvla", "atvla-distractor", "is it the crop's content?"),
        (
            "oracle",
            "pi0-mean4",
            "is the detail usable in a crop at this scale?",
        ),
        (
            "atvla-forced",
            "atvla-never",
            "does refining every call help?",
        ),
    ];
    pairs
        .iter()
        .filter_map(|&(x, y, q)| {
            let ra = rows.iter().find(|r| r.key == x)?;
            let rb = rows.iter().find(|r| r.key == y)?;
            let paired = crate::stats::paired(&ra.successes(), &rb.successes(), 10_000, 17)?;
            Some(Test {
                a: ra.label.clone(),
                b: rb.label.clone(),
                question: q,
                paired,
            })
        })
        .collect()
}

pub(crate) fn tests_table(tests: &[Test]) -> String {
    let mut t = String::from(
        "| comparison (paired, same seeds) | question | only first succeeds | only second | difference | 95 % bootstrap CI | exact McNemar p |\n\
         |---|---|---:|---:|---:|---|---:|\n",
    );
    for x in tests {
        let p = &x.paired;
        let _ = writeln!(
            t,
            "| {} vs {} | {} | {} | {} | {:+.3} | [{:+.3}, {:+.3}] | {:.4} |",
            x.a,
            x.b,
            x.question,
            p.only_a,
            p.only_b,
            p.difference,
            p.difference_ci95.0,
            p.difference_ci95.1,
            p.p_value
        );
    }
    t
}

pub(crate) fn table(rows: &[Row]) -> String {
    let base = rows
        .iter()
        .find(|r| r.key == "pi0")
        .map(|r| r.summary.secs_per_step)
        .unwrap_or(0.0);
    let mut t = String::from(
        "| row | success | 95 % CI | reach (ends over the plate) | median miss (px at 448) | aim slope (± se) | trigger rate | invalid rollouts | crop hit | cost vs π0 |\n\
         |---|---:|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let s = &r.summary;
        let cost = if r.steps.is_some() && base > 0.0 {
            format!("{:.2}×", s.secs_per_step / base)
        } else {
            "-".into()
        };
        let _ = writeln!(
            t,
            "| {} | {} / {} | [{:.2}, {:.2}] | {:.2} | {:.1} | {} | {:.2} | {} | {} | {} |",
            r.label,
            s.successes,
            s.episodes,
            s.success_ci95.0,
            s.success_ci95.1,
            s.reach_rate,
            s.median_final_distance_px,
            s.aim_text(),
            s.trigger_rate,
            s.invalid_rollouts,
            s.crop_hit_rate.map_or("-".into(), |h| format!("{h:.2}")),
            cost
        );
    }
    t
}
