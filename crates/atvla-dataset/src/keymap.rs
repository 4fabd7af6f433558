//! Dataset keys → the embodiment's request keys. LeRobot's LIBERO datasets name cameras
//! `observation.images.image` / `observation.images.wrist_image`, openpi's
//! (`examples/libero/convert_libero_data_to_lerobot.py`) `image` / `wrist_image` with `state` and
//! `actions`; both map onto the keys the `libero` embodiment adapter of `atvla-serve` reads
//! (`observation/image`, `observation/wrist_image`, `observation/state`, and `actions`), as
//! openpi's LIBERO repack transform does (`src/openpi/training/config.py::LeRobotLiberoDataConfig`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::dataset::Sample;
use crate::error::{DatasetError, Result};
use crate::info::DatasetInfo;

/// `dataset key → embodiment key`, for cameras, vectors and the action.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyMap {
    pub name: String,
    pub keys: BTreeMap<String, String>,
    /// The dataset key chunked as the action (`delta_timestamps`).
    pub action: String,
}

impl KeyMap {
    fn preset(name: &str, pairs: &[(&str, &str)], action: &str) -> Self {
        Self {
            name: name.into(),
            keys: pairs
                .iter()
                .map(|(a, b)| ((*a).to_owned(), (*b).to_owned()))
                .collect(),
            action: action.into(),
        }
    }

    /// `lerobot/libero`, `HuggingFaceVLA/libero`.
    pub fn lerobot_libero() -> Self {
        Self::preset(
            "lerobot-libero",
            &[
                ("observation.images.image", "observation/image"),
                ("observation.images.wrist_image", "observation/wrist_image"),
                ("observation.state", "observation/state"),
                ("action", "actions"),
            ],
            "action",
        )
    }

    /// openpi's `physical-intelligence/libero`.
    pub fn openpi_libero() -> Self {
        Self::preset(
            "openpi-libero",
            &[
                ("image", "observation/image"),
                ("wrist_image", "observation/wrist_image"),
                ("state", "observation/state"),
                ("actions", "actions"),
            ],
            "actions",
        )
    }

    /// One camera under LeRobot's names (`observation.images.image`, `observation.state`,
    /// `action`): LIBERO's keys without the wrist view, as the embedded tabletop records.
    pub fn lerobot_single_camera() -> Self {
        Self::preset(
            "lerobot-single-camera",
            &[
                ("observation.images.image", "observation/image"),
                ("observation.state", "observation/state"),
                ("action", "actions"),
            ],
            "action",
        )
    }

    /// The preset whose dataset keys are all present in `info` (the two-camera presets first,
    /// so a LIBERO dataset keeps its wrist view).
    pub fn detect(info: &DatasetInfo) -> Result<Self> {
        [
            Self::lerobot_libero(),
            Self::openpi_libero(),
            Self::lerobot_single_camera(),
        ]
        .into_iter()
        .find(|m| m.check(info).is_ok())
        .ok_or_else(|| {
            DatasetError::Invalid(format!(
                "no key-map preset fits the features {:?}",
                info.features.keys().collect::<Vec<_>>()
            ))
        })
    }

    /// Every mapped dataset key must be a feature.
    pub fn check(&self, info: &DatasetInfo) -> Result<()> {
        for k in self.keys.keys().chain(std::iter::once(&self.action)) {
            if !info.features.contains_key(k) {
                return Err(DatasetError::Invalid(format!(
                    "key map `{}`: the dataset has no feature `{k}`",
                    self.name
                )));
            }
        }
        Ok(())
    }

    /// Renames the sample's keys (unmapped keys are dropped; pads follow their key).
    pub fn apply(&self, mut s: Sample) -> Sample {
        fn rename<V>(
            m: BTreeMap<String, V>,
            f: impl Fn(&str) -> Option<String>,
        ) -> BTreeMap<String, V> {
            m.into_iter()
                .filter_map(|(k, v)| f(&k).map(|k| (k, v)))
                .collect()
        }
        let key = |k: &str| self.keys.get(k).cloned();
        let pad = |k: &str| {
            k.strip_suffix("_is_pad")
                .and_then(|b| self.keys.get(b))
                .map(|b| format!("{b}_is_pad"))
        };
        s.images = rename(s.images, key);
        s.values = rename(s.values, key);
        s.query_rows = rename(s.query_rows, key);
        s.pads = rename(s.pads, pad);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{LeRobotDataset, SampleSpec};

    #[test]
    fn lerobot_keys_map_to_the_libero_adapter() {
        let ds = LeRobotDataset::open(
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/v30_images"),
        )
        .unwrap();
        let m = KeyMap::detect(&ds.info).unwrap();
        assert_eq!(m, KeyMap::lerobot_libero());
        assert!(KeyMap::openpi_libero()
            .check(&ds.info)
            .unwrap_err()
            .to_string()
            .contains("no feature `actions`"));
        let s = m.apply(
            ds.get(5, &SampleSpec::action_chunk(&m.action, 4, ds.fps()))
                .unwrap(),
        );
        assert_eq!(
            s.images.keys().collect::<Vec<_>>(),
            ["observation/image", "observation/wrist_image"]
        );
        assert_eq!(s.values["actions"].shape, vec![4, 7]);
        assert_eq!(s.values["observation/state"].shape, vec![8]);
        assert!(s.pads.contains_key("actions_is_pad"));
    }
}
