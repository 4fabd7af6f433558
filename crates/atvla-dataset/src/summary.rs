//! `atvla dataset info`: features, tasks and episodes of a dataset as plain text tables.

use std::fmt::Write;

use serde_json::Value;

use crate::dataset::LeRobotDataset;
use crate::info::FeatureKind;

fn names_summary(v: &Value) -> String {
    let flat: Vec<String> = match v {
        Value::Array(a) => a
            .iter()
            .flat_map(|x| x.as_array().cloned().unwrap_or_else(|| vec![x.clone()]))
            .filter_map(|x| x.as_str().map(str::to_owned))
            .collect(),
        Value::Object(o) => o
            .values()
            .flat_map(|x| x.as_array().cloned().unwrap_or_default())
            .filter_map(|x| x.as_str().map(str::to_owned))
            .collect(),
        _ => Vec::new(),
    };
    match flat.len() {
        0 => "-".into(),
        1..=4 => flat.join(", "),
        n => format!("{}, … ({n})", flat[..3].join(", ")),
    }
}

pub fn summary(ds: &LeRobotDataset) -> String {
    let i = &ds.info;
    let mut s = String::new();
    let _ = writeln!(s, "{}", ds.root.display());
    let _ = writeln!(
        s,
        "codebase {}  fps {}  robot {}  episodes {}  frames {}  tasks {}",
        i.codebase_version,
        i.fps,
        i.robot_type.as_deref().unwrap_or("-"),
        ds.episodes.len(),
        ds.len(),
        ds.tasks.len()
    );
    let _ = writeln!(s, "\nfeatures:");
    let _ = writeln!(s, "  {:<36} {:<10} {:<14} names", "key", "dtype", "shape");
    for (k, f) in &i.features {
        let dtype = match &f.kind {
            FeatureKind::Image => "image".to_owned(),
            FeatureKind::Video => {
                let codec = f
                    .video_info
                    .as_ref()
                    .and_then(|v| v.get("video.codec"))
                    .and_then(Value::as_str)
                    .unwrap_or("?");
                format!("video/{codec}")
            }
            FeatureKind::Text => "string".to_owned(),
            FeatureKind::Numeric(d) => d.clone(),
        };
        let shape = format!("{:?}", f.shape);
        let _ = writeln!(
            s,
            "  {k:<36} {dtype:<10} {shape:<14} {}",
            names_summary(&f.names)
        );
    }
    let _ = writeln!(s, "\ntasks:");
    for (t, name) in &ds.tasks {
        let _ = writeln!(s, "  {t:>4}  {name}");
    }
    let lens: Vec<usize> = ds.episodes.iter().map(|e| e.length).collect();
    if let (Some(min), Some(max)) = (lens.iter().min(), lens.iter().max()) {
        let mean = lens.iter().sum::<usize>() as f64 / lens.len() as f64;
        let _ = writeln!(
            s,
            "\nepisodes: length min {min}  mean {mean:.1}  max {max} frames ({:.1} s mean)",
            mean / i.fps
        );
    }
    let _ = writeln!(
        s,
        "  {:>7} {:>7} {:>15}  tasks",
        "episode", "length", "rows"
    );
    const SHOWN: usize = 20;
    for e in ds.episodes.iter().take(SHOWN) {
        let _ = writeln!(
            s,
            "  {:>7} {:>7} {:>15}  {}",
            e.episode_index,
            e.length,
            format!("{}..{}", e.from, e.to),
            e.tasks.join(" | ")
        );
    }
    if ds.episodes.len() > SHOWN {
        let _ = writeln!(s, "  … {} more", ds.episodes.len() - SHOWN);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_lists_features_tasks_and_episodes() {
        let ds = LeRobotDataset::open(
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/v30_video"),
        )
        .unwrap();
        let s = summary(&ds);
        assert!(s.contains("codebase v3.0  fps 10"), "{s}");
        assert!(s.contains("episodes 3  frames 35  tasks 2"), "{s}");
        assert!(s.contains("video/av1") && s.contains("[24, 36, 3]"), "{s}");
        assert!(
            s.contains("open the top drawer") && s.contains("12..19"),
            "{s}"
        );
        assert!(s.contains("a0, a1, a2, … (7)"), "{s}");
    }
}
