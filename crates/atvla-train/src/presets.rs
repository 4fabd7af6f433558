//! The built-in presets: JSON files beside the code (`presets/train/`, `presets/curriculum/`),
//! read by the same deserialiser as a user's file and loaded by name; a name that is neither a
//! preset nor a file is refused with the closest preset suggested.

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::error::{Result, TrainError};

/// One kind of preset: its JSON texts by name.
pub struct Presets {
    /// What a name of this table is called in messages.
    kind: &'static str,
    table: &'static [(&'static str, &'static str)],
}

/// `atvla train --config NAME`.
pub const TRAIN: Presets = Presets {
    kind: "preset",
    table: &[
        (
            "lerobot-pi0-lora",
            include_str!("../presets/train/lerobot-pi0-lora.json"),
        ),
        (
            "paper-lora",
            include_str!("../presets/train/paper-lora.json"),
        ),
    ],
};

/// `atvla train --curriculum NAME`.
pub const CURRICULUM: Presets = Presets {
    kind: "curriculum preset",
    table: &[
        (
            "atvla-paper",
            include_str!("../presets/curriculum/atvla-paper.json"),
        ),
        (
            "atvla-tiny",
            include_str!("../presets/curriculum/atvla-tiny.json"),
        ),
        (
            "atvla-demo",
            include_str!("../presets/curriculum/atvla-demo.json"),
        ),
        (
            "atvla-demo-quick",
            include_str!("../presets/curriculum/atvla-demo-quick.json"),
        ),
    ],
};

impl Presets {
    pub fn names(&self) -> Vec<&'static str> {
        self.table.iter().map(|(n, _)| *n).collect()
    }

    /// The JSON text of preset `name`.
    pub fn json(&self, name: &str) -> Option<&'static str> {
        self.table.iter().find(|(n, _)| *n == name).map(|(_, j)| *j)
    }

    /// Preset `name`, parsed (the caller validates).
    pub fn preset<T: DeserializeOwned>(&self, name: &str) -> Result<T> {
        let json = self
            .json(name)
            .ok_or_else(|| TrainError::Config(self.not_found(name)))?;
        serde_json::from_str(json)
            .map_err(|e| TrainError::Config(format!("{} `{name}`: {e}", self.kind)))
    }

    /// A preset name or a JSON file of the same fields, parsed (the caller validates).
    pub fn load<T: DeserializeOwned>(&self, name_or_path: &str) -> Result<T> {
        if self.json(name_or_path).is_some() {
            return self.preset(name_or_path);
        }
        let p = Path::new(name_or_path);
        if !p.is_file() {
            return Err(TrainError::Config(self.not_found(name_or_path)));
        }
        let text = std::fs::read_to_string(p).map_err(|e| TrainError::io(p, e))?;
        serde_json::from_str(&text).map_err(|e| TrainError::file(p, e.to_string()))
    }

    /// Why `name` was refused: neither a preset nor a file, the presets listed, the closest one
    /// suggested when it is near (a typo).
    pub fn not_found(&self, name: &str) -> String {
        let names = self.names();
        let mut msg = format!(
            "`{name}` is neither a {} ({}) nor a file",
            self.kind,
            names.join(", ")
        );
        if let Some(near) = closest(name, &names) {
            msg += &format!("; did you mean `{near}`?");
        }
        msg
    }
}

/// The candidate nearest to `name` by edit distance, if it is within a third of its length
/// (at least 2 edits).
pub fn closest<'a>(name: &str, candidates: &[&'a str]) -> Option<&'a str> {
    let limit = (name.chars().count() / 3).max(2);
    candidates
        .iter()
        .map(|c| (edit_distance(name, c), *c))
        .filter(|(d, _)| *d <= limit)
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

/// Levenshtein distance over characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut row = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            row[j + 1] = (prev[j] + usize::from(ca != *cb))
                .min(prev[j + 1] + 1)
                .min(row[j] + 1);
        }
        prev = row;
    }
    prev[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_typo_gets_the_nearest_preset_and_a_stranger_none() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "ab"), 2);
        let names = CURRICULUM.names();
        assert_eq!(closest("atvla-papr", &names), Some("atvla-paper"));
        assert_eq!(closest("atvla_demo", &names), Some("atvla-demo"));
        assert_eq!(closest("paper", &names), None);
        let m = TRAIN.not_found("paper-lor");
        assert!(
            m.contains("(lerobot-pi0-lora, paper-lora)")
                && m.ends_with("did you mean `paper-lora`?"),
            "{m}"
        );
        assert!(!TRAIN.not_found("runs/cfg.json").contains("did you mean"));
    }
}
