//! Where each model input comes from in the dataset ([`Layout`]): the camera feeding each
//! model slot, the vectors making the state, the action's key, checked once against the
//! dataset, the embodiment and the model.

use atvla::Pi0Config;
use atvla_dataset::keymap::KeyMap;
use atvla_dataset::{LeRobotDataset, SampleSpec};
use atvla_embodiment::{Embodiment, KeyPath};

use crate::error::{Result, TrainError};

fn joined(k: &KeyPath) -> String {
    k.0.join("/")
}

/// The dataset key the key map renames to `request` (`None` if no key maps there).
fn dataset_key<'m>(map: &'m KeyMap, request: &str) -> Option<&'m str> {
    map.keys
        .iter()
        .find(|(_, v)| v.as_str() == request)
        .map(|(k, _)| k.as_str())
}

/// Where each model input comes from in the dataset, checked once against the dataset, the
/// embodiment and the model, with an error naming the first thing that does not fit.
#[derive(Debug, Clone)]
pub struct Layout {
    /// Per model camera slot: the dataset camera feeding it (`None`: always masked).
    pub slots: Vec<Option<String>>,
    /// Dataset vector keys concatenated into the state, in the embodiment's order.
    pub state_keys: Vec<String>,
    /// The dataset key chunked as the action.
    pub action_key: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub horizon: usize,
}

impl Layout {
    pub fn new(
        ds: &LeRobotDataset,
        map: &KeyMap,
        emb: &Embodiment,
        model: &Pi0Config,
    ) -> Result<Self> {
        let slots = camera_slots(ds, map, emb)?;
        let (state_keys, state_dim) = state_layout(ds, map, emb, model)?;
        let (action_key, action_dim) = action_layout(ds, map, emb, model)?;
        Ok(Self {
            slots,
            state_keys,
            action_key,
            state_dim,
            action_dim,
            horizon: model.action_horizon,
        })
    }

    /// LeRobot's `delta_timestamps` for the action chunk.
    pub fn sample_spec(&self, fps: f64) -> SampleSpec {
        SampleSpec::action_chunk(&self.action_key, self.horizon, fps)
    }

    /// The concatenated state of dataset row `i` as f64.
    pub(super) fn state_row(&self, ds: &LeRobotDataset, i: usize) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.state_dim);
        for k in &self.state_keys {
            if let Some((d, v)) = ds.vectors.get(k) {
                out.extend(v[i * d..(i + 1) * d].iter().map(|&x| x as f64));
            }
        }
        out
    }
}

/// The error of a dataset, key map, embodiment and model that do not fit together.
fn mismatch<T>(m: String) -> Result<T> {
    Err(TrainError::Mismatch(m))
}

/// Per model camera slot, the dataset camera the key map feeds it (an image or video
/// feature); a camera the embodiment requires must be mapped.
fn camera_slots(
    ds: &LeRobotDataset,
    map: &KeyMap,
    emb: &Embodiment,
) -> Result<Vec<Option<String>>> {
    let spec = emb.spec();
    let mut slots = vec![None; spec.num_slots];
    for cam in &spec.cameras {
        let req = joined(&cam.key);
        match dataset_key(map, &req) {
            Some(k) => {
                let f = ds.info.feature(k)?;
                if !matches!(
                    f.kind,
                    atvla_dataset::info::FeatureKind::Image
                        | atvla_dataset::info::FeatureKind::Video
                ) {
                    return mismatch(format!(
                        "camera `{req}` of embodiment `{}` maps to dataset key `{k}`, which \
                         is not an image or video feature",
                        emb.name()
                    ));
                }
                slots[cam.slot] = Some(k.to_owned());
            }
            None if cam.required => {
                return mismatch(format!(
                    "embodiment `{}` requires camera `{req}`, and key map `{}` maps no \
                     dataset key to it (dataset cameras: {:?})",
                    emb.name(),
                    map.name,
                    camera_keys(ds)
                ))
            }
            None => {}
        }
    }
    Ok(slots)
}

/// The dataset vectors concatenated into the state, in the embodiment's order, and their
/// total width, which must be the embodiment's and fit the model.
fn state_layout(
    ds: &LeRobotDataset,
    map: &KeyMap,
    emb: &Embodiment,
    model: &Pi0Config,
) -> Result<(Vec<String>, usize)> {
    let spec = emb.spec();
    let mut state_keys = Vec::new();
    let mut state_dim = 0;
    for k in &spec.state.keys {
        let req = joined(k);
        let Some(dk) = dataset_key(map, &req) else {
            return mismatch(format!(
                "embodiment `{}` reads the state from `{req}`, and key map `{}` maps no \
                 dataset key to it",
                emb.name(),
                map.name
            ));
        };
        let (d, _) = ds.vectors.get(dk).ok_or_else(|| {
            TrainError::Mismatch(format!("dataset key `{dk}` (state) is not a vector"))
        })?;
        state_dim += d;
        state_keys.push(dk.to_owned());
    }
    if state_dim != spec.state.dim {
        return mismatch(format!(
            "the dataset's state ({}) has {state_dim} dims, embodiment `{}` expects {}",
            state_keys.join(" + "),
            emb.name(),
            spec.state.dim
        ));
    }
    if state_dim > model.max_state_dim {
        return mismatch(format!(
            "the state has {state_dim} dims, the model takes at most {}",
            model.max_state_dim
        ));
    }
    Ok((state_keys, state_dim))
}

/// The dataset vector chunked as the action and its width, which must be the embodiment's
/// and fit the model.
fn action_layout(
    ds: &LeRobotDataset,
    map: &KeyMap,
    emb: &Embodiment,
    model: &Pi0Config,
) -> Result<(String, usize)> {
    let spec = emb.spec();
    let action_key = map.action.clone();
    let (ad, _) = ds.vectors.get(&action_key).ok_or_else(|| {
        TrainError::Mismatch(format!(
            "dataset key `{action_key}` (action) is not a vector"
        ))
    })?;
    if *ad != spec.action_dim {
        return mismatch(format!(
            "the dataset's actions (`{action_key}`) have {ad} dims, embodiment `{}` has {}",
            emb.name(),
            spec.action_dim
        ));
    }
    if *ad > model.max_action_dim {
        return mismatch(format!(
            "the actions have {ad} dims, the model takes at most {}",
            model.max_action_dim
        ));
    }
    Ok((action_key, *ad))
}

fn camera_keys(ds: &LeRobotDataset) -> Vec<String> {
    ds.info
        .features
        .iter()
        .filter(|(_, f)| {
            matches!(
                f.kind,
                atvla_dataset::info::FeatureKind::Image | atvla_dataset::info::FeatureKind::Video
            )
        })
        .map(|(k, _)| k.clone())
        .collect()
}
