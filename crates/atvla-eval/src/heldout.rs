//! The held-out episodes a run never trained on, as policy observations with their recorded
//! action chunks: the episode-disjoint calibration set of Appendix "Threshold Calibration"
//! (eq. threshold-selection) and the set `atvla eval offline` scores.
//!
//! The split is [`run_split`] (`atvla_train::data`), the one function the trainer also calls,
//! so `atvla calibrate` reads exactly the episodes `data.calibration_fraction` held out of that
//! run.

use std::path::{Path, PathBuf};

use atvla::policy::atvla::Observation;
use atvla::Pi0Config;
use atvla_dataset::keymap::KeyMap;
use atvla_dataset::{LeRobotDataset, SampleSpec};
use atvla_embodiment::Embodiment;

use crate::error::{Error, Result};
pub use atvla_train::data::run_split;
use atvla_train::data::{Layout, Targets};

/// The run directory's `train_config.json` for a checkpoint exported by `atvla train`
/// (`RUN/checkpoints/NNNNNN/pretrained_model`), if `checkpoint` is one.
pub fn run_config_of(checkpoint: &Path) -> Option<PathBuf> {
    let run = checkpoint.parent()?.parent()?.parent()?;
    let p = run.join("train_config.json");
    p.is_file().then_some(p)
}

/// Dataset rows of whole episodes `episodes` (in that order), as [`atvla_dataset::loader::Split`] lists its rows.
pub fn episode_rows(ds: &LeRobotDataset, episodes: &[i64]) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for &e in episodes {
        let ep = ds.episode(e)?;
        out.extend(ep.from as usize..ep.to as usize);
    }
    Ok(out)
}

/// The rows of `rows` whose frame index is a multiple of `stride` (every frame at 1): the same
/// frames of each episode whatever else is selected.
pub fn strided(ds: &LeRobotDataset, rows: &[usize], stride: usize) -> Result<Vec<usize>> {
    if stride == 0 {
        return Err(Error::Config("--stride must be at least 1".into()));
    }
    let mut out = Vec::new();
    for &r in rows {
        let f = *ds
            .frame_index
            .get(r)
            .ok_or_else(|| Error::Mismatch(format!("row {r} is outside the {} rows", ds.len())))?;
        if f % stride as i64 == 0 {
            out.push(r);
        }
    }
    Ok(out)
}

/// One held-out frame: what the policy sees, and what the robot did.
#[derive(Debug, Clone)]
pub struct HeldOutSample {
    pub episode: i64,
    pub frame: i64,
    /// Global dataset index.
    pub index: i64,
    /// Original-resolution images per model slot, the normalised state and the task.
    pub observation: Observation,
    /// The recorded chunk in model space.
    pub targets: Targets,
}

/// Held-out rows of one dataset, read through the embodiment exactly as training reads them.
pub struct HeldOut {
    ds: LeRobotDataset,
    layout: Layout,
    embodiment: Embodiment,
    spec: SampleSpec,
    /// Dataset rows, in evaluation order.
    pub rows: Vec<usize>,
}

impl HeldOut {
    /// Checks the dataset against the embodiment (with its norm stats) and the model.
    pub fn new(
        ds: LeRobotDataset,
        map: &KeyMap,
        embodiment: Embodiment,
        model: &Pi0Config,
        rows: Vec<usize>,
    ) -> Result<Self> {
        if rows.is_empty() {
            return Err(Error::Config("no held-out frames to evaluate".into()));
        }
        let layout = Layout::new(&ds, map, &embodiment, model)?;
        let spec = layout.sample_spec(ds.fps());
        Ok(Self {
            ds,
            layout,
            embodiment,
            spec,
            rows,
        })
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Episodes of the selected rows, ascending.
    pub fn episodes(&self) -> Vec<i64> {
        let mut e: Vec<i64> = self
            .rows
            .iter()
            .map(|&r| self.ds.episode_index[r])
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }

    /// The `k`-th selected row as an observation and its targets.
    pub fn get(&self, k: usize) -> Result<HeldOutSample> {
        let row = *self
            .rows
            .get(k)
            .ok_or_else(|| Error::Config(format!("held-out sample {k} of {}", self.rows.len())))?;
        let s = self.ds.get(row, &self.spec)?;
        let images = self.layout.frames(&s)?;
        let targets = self.layout.targets(&s, &self.embodiment)?;
        Ok(HeldOutSample {
            episode: s.episode_index,
            frame: s.frame_index,
            index: s.index,
            observation: Observation {
                images,
                state: targets.state.model.clone(),
                prompt: s.task.clone(),
                crop: None,
            },
            targets,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use atvla_dataset::loader::episode_split;
    use atvla_train::config::TrainConfig;

    fn fixture() -> LeRobotDataset {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../atvla-dataset/tests/fixtures/v30_images");
        LeRobotDataset::open(root).unwrap()
    }

    #[test]
    fn run_split_is_the_trainers_episode_split() {
        let ds = fixture();
        let mut cfg = TrainConfig::preset("lerobot-pi0-lora").unwrap();
        cfg.data.calibration_fraction = 0.34;
        for seed in [0, 1, 7] {
            cfg.seed = seed;
            let s = run_split(&ds, &cfg).unwrap();
            assert_eq!(s, episode_split(&ds, 0.34, seed).unwrap());
            assert_eq!(s.calibration_episodes.len(), 1);
            // Every held-out row belongs to a held-out episode, and episode_rows lists them.
            assert_eq!(
                episode_rows(&ds, &s.calibration_episodes).unwrap(),
                s.calibration
            );
        }
    }

    #[test]
    fn stride_keeps_frame_multiples_per_episode() {
        let ds = fixture();
        let all: Vec<usize> = (0..ds.len()).collect();
        assert_eq!(strided(&ds, &all, 1).unwrap(), all);
        let s3 = strided(&ds, &all, 3).unwrap();
        assert!(s3.iter().all(|&r| ds.frame_index[r] % 3 == 0));
        // Each episode starts at frame 0, which is always kept.
        for e in &ds.episodes {
            assert!(s3.contains(&(e.from as usize)));
        }
        let expected = all.iter().filter(|&&r| ds.frame_index[r] % 3 == 0).count();
        assert_eq!(s3.len(), expected);
        assert!(strided(&ds, &all, 0).is_err());
        assert!(episode_rows(&ds, &[99]).is_err());
    }

    #[test]
    fn run_config_is_found_beside_an_exported_checkpoint() {
        let tmp = tempfile::tempdir().unwrap();
        let ckpt = tmp.path().join("checkpoints/000004/pretrained_model");
        std::fs::create_dir_all(&ckpt).unwrap();
        assert_eq!(run_config_of(&ckpt), None);
        std::fs::write(tmp.path().join("train_config.json"), "{}").unwrap();
        assert_eq!(
            run_config_of(&ckpt),
            Some(tmp.path().join("train_config.json"))
        );
    }
}
