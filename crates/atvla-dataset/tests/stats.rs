//! `atvla dataset stats` numbers against the references on the lerobot-written fixtures: openpi's own
//! `RunningStats` (run by the fixture generator over the same 50-step samples) and the
//! `meta/stats.json` lerobot 0.6.1 wrote while recording.

use std::collections::BTreeMap;
use std::path::PathBuf;

use atvla_dataset::stats::{lerobot_stats, lerobot_stats_json, norm_stats_json, openpi_norm_stats};
use atvla_dataset::LeRobotDataset;
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn read_json(p: PathBuf) -> Value {
    serde_json::from_str(&std::fs::read_to_string(&p).expect("read")).expect("json")
}

/// Flattens nested numeric arrays.
fn flat(v: &Value, out: &mut Vec<f64>) {
    match v {
        Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
        Value::Number(n) => out.push(n.as_f64().expect("number")),
        other => panic!("not numeric: {other}"),
    }
}

/// Distance in units in the last place of `y`: JSON text → f64 in serde_json (without its
/// `float_roundtrip` feature) may land one ulp off the number Python printed.
fn ulps(x: f64, y: f64) -> f64 {
    let ulp = (y.abs().max(f64::MIN_POSITIVE) * f64::EPSILON).max(f64::from_bits(1));
    (x - y).abs() / ulp
}

/// Largest |ours − theirs| / max(1, |theirs|) over every statistic of every key, by statistic,
/// counting differences within 2 ulps (the JSON parse) as none.
fn worst(ours: &Value, theirs: &Value) -> BTreeMap<String, f64> {
    let mut w = BTreeMap::new();
    let to = theirs.as_object().expect("object");
    assert_eq!(
        ours.as_object().expect("object").len(),
        to.len(),
        "same keys"
    );
    for (key, stats) in to {
        for (stat, tv) in stats.as_object().expect("stats") {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            flat(&ours[key][stat], &mut a);
            flat(tv, &mut b);
            assert_eq!(a.len(), b.len(), "{key}/{stat}");
            for (x, y) in a.iter().zip(&b) {
                let e = if ulps(*x, *y) <= 2.0 {
                    0.0
                } else {
                    (x - y).abs() / y.abs().max(1.0)
                };
                if e > 0.0 && std::env::var("STATS_DEBUG").is_ok() {
                    eprintln!("{key}/{stat}: {x} vs {y}");
                }
                let slot = w.entry(stat.clone()).or_insert(0.0f64);
                *slot = slot.max(e);
            }
        }
    }
    w
}

#[test]
fn openpi_norm_stats_equal_running_stats() {
    let ds = LeRobotDataset::open(fixture("v30_images")).expect("open");
    let ours = norm_stats_json(
        &openpi_norm_stats(&ds, "observation.state", "action", 50, &mut |_, _| {}).expect("stats"),
    );
    let theirs = read_json(fixture("v30_images/expected_norm_stats.json"));
    let w = worst(&ours["norm_stats"], &theirs["norm_stats"]);
    eprintln!("openpi: worst relative error per statistic {w:?}");
    // Same float32 arithmetic and histogram as numpy: bit-identical.
    assert!(w.values().all(|&e| e == 0.0), "{w:?}");
}

#[test]
fn lerobot_stats_equal_meta_stats_json() {
    let ds = LeRobotDataset::open(fixture("v30_images")).expect("open");
    let ours = lerobot_stats_json(&ds, &lerobot_stats(&ds, &mut |_, _| {}).expect("stats"));
    let theirs = read_json(fixture("v30_images/meta/stats.json"));
    let w = worst(&ours, &theirs);
    eprintln!("lerobot: worst relative error per statistic {w:?}");
    assert!(w.values().all(|&e| e == 0.0), "{w:?}");
}
