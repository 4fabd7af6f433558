//! The trainer's input: one batch of observations and action chunks, and where batches come
//! from.

use candle_core::Tensor;

use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::model::prefix::PrefixInputs;
use crate::objective::grounding::RegionTarget;

/// The crop inputs of a batch (eq. aug-prefix in training): one crop per row, cut from the row's
/// original frame and resized to the model's input size, appended after the base prefix.
#[derive(Debug, Clone)]
pub struct CropBatch {
    /// `[B, 3, S, S]` f32 in `[-1, 1]` (any content where `present` is false).
    pub images: Tensor,
    /// Per row `(x1/W, y1/H, x2/W, y2/H)` in the original frame: the crop-position MLP's input.
    pub boxes: Vec<[f32; 4]>,
    /// Per row: false takes the base-only path (crop dropout, an invalid rollout).
    pub present: Vec<bool>,
    /// The annotated camera (the crop segment's bookkeeping in [`crate::model::PrefixLayout`]);
    /// a rollout crop may come from another view, as at deployment.
    pub camera: usize,
    /// Per row, `Ω` of the decisive detail over the crop's `grid²` patches (row-major), for the
    /// crop-grounding term ([`crate::objective::Objectives::lambda_ag_crop`]); `None` where the
    /// row has no crop, no detail, or a crop that misses it. Empty: no row has one.
    pub detail: Vec<Option<Vec<bool>>>,
}

/// One training batch, already normalised and padded to the model's sizes.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, C, 3, S, S]` f32 in `[-1, 1]`, `C` camera views.
    pub images: Tensor,
    /// `[B][C]`: false for a missing camera.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B][L]` token ids and `[B][L]` validity.
    pub lang_tokens: Vec<Vec<u32>>,
    pub lang_masks: Vec<Vec<bool>>,
    /// `[B, max_state_dim]`.
    pub state: Tensor,
    /// `[B, H, max_action_dim]`.
    pub actions: Tensor,
    /// `[B][H]`: true where the chunk ran past the episode's end (LeRobot's
    /// `action_is_pad`). π0's loss does not mask these (LeRobot 0.6.1 `PI0Policy.forward`
    /// trains on the repeated last action), so they are carried for other objectives.
    pub action_is_pad: Vec<Vec<bool>>,
    /// The dataset's real action dimension (`≤ max_action_dim`): the loss is truncated to it.
    pub action_dim: usize,
    /// Fixed flow-matching noise `[B, H, max_action_dim]` (tests, parity); sampled if `None`.
    pub noise: Option<Tensor>,
    /// Fixed times, one per row; sampled if `None`.
    pub time: Option<Vec<f32>>,
    /// The crop segment, if the stage trains with crops.
    pub crop: Option<CropBatch>,
    /// Per row, the task-relevant region `b_gt` (`L_ag`'s `Ω`, `L_cp`'s box;
    /// [`crate::objective::grounding`]); empty when the batch carries none.
    pub grounding: Vec<Option<RegionTarget>>,
}

impl Batch {
    /// Rows in the batch.
    pub fn len(&self) -> usize {
        self.lang_tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lang_tokens.is_empty()
    }

    /// Checks every shape against `cfg`, naming the first mismatch.
    pub fn validate(&self, cfg: &Pi0Config) -> Result<()> {
        let b = self.len();
        if b == 0 {
            return Err(Error::input("batch: no rows"));
        }
        let cams = self.validate_observation(cfg)?;
        self.validate_actions(cfg)?;
        self.validate_extras(cfg, cams)
    }

    /// The observation's shapes (images, their masks, the prompt's masks); returns the number
    /// of cameras.
    fn validate_observation(&self, cfg: &Pi0Config) -> Result<usize> {
        let b = self.len();
        let img = self.images.dims();
        let px = cfg.vision.image_size;
        if img.len() != 5 || img[0] != b || img[2] != 3 || img[3] != px || img[4] != px {
            return Err(Error::input(format!(
                "batch: images are {img:?}, the model takes [{b}, cameras, 3, {px}, {px}]"
            )));
        }
        let cams = img[1];
        if self.image_masks.len() != b || self.image_masks.iter().any(|m| m.len() != cams) {
            return Err(Error::input(format!(
                "batch: image_masks must be [{b}][{cams}] (one flag per row and camera)"
            )));
        }
        if self.lang_masks.len() != b
            || self
                .lang_tokens
                .iter()
                .zip(&self.lang_masks)
                .any(|(t, m)| t.len() != m.len())
        {
            return Err(Error::input(
                "batch: lang_masks must match lang_tokens row by row",
            ));
        }
        Ok(cams)
    }

    /// The flow-matching inputs' shapes: state, actions and their padding, fixed noise.
    fn validate_actions(&self, cfg: &Pi0Config) -> Result<()> {
        let b = self.len();
        let (h, a, s) = (cfg.action_horizon, cfg.max_action_dim, cfg.max_state_dim);
        if self.state.dims() != [b, s] {
            return Err(Error::input(format!(
                "batch: state is {:?}, the model takes [{b}, {s}] (pad the robot state to {s})",
                self.state.dims()
            )));
        }
        if self.actions.dims() != [b, h, a] {
            return Err(Error::input(format!(
                "batch: actions are {:?}, the model takes [{b}, {h}, {a}] (horizon {h}, padded to {a})",
                self.actions.dims()
            )));
        }
        if self.action_dim == 0 || self.action_dim > a {
            return Err(Error::input(format!(
                "batch: the dataset's action dimension {} does not fit the model's {a}",
                self.action_dim
            )));
        }
        if self.action_is_pad.len() != b || self.action_is_pad.iter().any(|p| p.len() != h) {
            return Err(Error::input(format!(
                "batch: action_is_pad must be [{b}][{h}]"
            )));
        }
        if let Some(n) = &self.noise {
            if n.dims() != [b, h, a] {
                return Err(Error::input(format!(
                    "batch: noise is {:?}, the actions are [{b}, {h}, {a}]",
                    n.dims()
                )));
            }
        }
        Ok(())
    }

    /// What a batch may carry besides: the crop segment (cut from one of the `cams` cameras),
    /// the grounding targets, fixed times.
    fn validate_extras(&self, cfg: &Pi0Config, cams: usize) -> Result<()> {
        let b = self.len();
        let px = cfg.vision.image_size;
        if let Some(c) = &self.crop {
            let cd = c.images.dims();
            if cd != [b, 3, px, px] || c.boxes.len() != b || c.present.len() != b {
                return Err(Error::input(format!(
                    "batch: crops are {cd:?} with {} boxes and {} presence flags, the model takes \
                     [{b}, 3, {px}, {px}] and {b} of each",
                    c.boxes.len(),
                    c.present.len()
                )));
            }
            let patches = cfg.vision.grid() * cfg.vision.grid();
            if !c.detail.is_empty()
                && (c.detail.len() != b || c.detail.iter().flatten().any(|m| m.len() != patches))
            {
                return Err(Error::input(format!(
                    "batch: crop detail targets must be {b} rows of {patches} patch flags"
                )));
            }
            if let Some(i) = (0..c.detail.len()).find(|&i| c.detail[i].is_some() && !c.present[i]) {
                return Err(Error::input(format!(
                    "batch: row {i} has a crop detail target but no crop"
                )));
            }
            if c.camera >= cams {
                return Err(Error::input(format!(
                    "batch: crops are cut from camera {}, the batch has {cams}",
                    c.camera
                )));
            }
        }
        if !self.grounding.is_empty() && self.grounding.len() != b {
            return Err(Error::input(format!(
                "batch: {} grounding targets for {b} rows",
                self.grounding.len()
            )));
        }
        if let Some(t) = &self.time {
            if t.len() != b {
                return Err(Error::input(format!(
                    "batch: {} times for {b} rows",
                    t.len()
                )));
            }
        }
        Ok(())
    }

    /// Rows `start..start + len` as a batch of their own (every per-row field cut alike; the
    /// crop segment and the region targets kept when the batch has them).
    pub fn rows(&self, start: usize, len: usize) -> Result<Batch> {
        let b = self.len();
        if start + len > b || len == 0 {
            return Err(Error::input(format!(
                "rows {start}..{} of a batch of {b}",
                start + len
            )));
        }
        let range = start..start + len;
        let cut = |t: &Tensor| t.narrow(0, start, len);
        fn part<T: Clone>(v: &[T], r: std::ops::Range<usize>, what: &str) -> Result<Vec<T>> {
            v.get(r.clone()).map(<[T]>::to_vec).ok_or_else(|| {
                Error::input(format!("batch: {what} has {} rows, not {}", v.len(), r.end))
            })
        }
        Ok(Batch {
            images: cut(&self.images)?,
            image_masks: part(&self.image_masks, range.clone(), "image_masks")?,
            lang_tokens: part(&self.lang_tokens, range.clone(), "lang_tokens")?,
            lang_masks: part(&self.lang_masks, range.clone(), "lang_masks")?,
            state: cut(&self.state)?,
            actions: cut(&self.actions)?,
            action_is_pad: part(&self.action_is_pad, range.clone(), "action_is_pad")?,
            action_dim: self.action_dim,
            noise: self.noise.as_ref().map(cut).transpose()?,
            time: match &self.time {
                Some(t) => Some(part(t, range.clone(), "time")?),
                None => None,
            },
            crop: match &self.crop {
                Some(c) => Some(CropBatch {
                    images: cut(&c.images)?,
                    boxes: part(&c.boxes, range.clone(), "crop boxes")?,
                    present: part(&c.present, range.clone(), "crop present")?,
                    camera: c.camera,
                    detail: if c.detail.is_empty() {
                        Vec::new()
                    } else {
                        part(&c.detail, range.clone(), "crop detail")?
                    },
                }),
                None => None,
            },
            grounding: if self.grounding.is_empty() {
                Vec::new()
            } else {
                part(&self.grounding, range, "grounding")?
            },
        })
    }

    /// The prefix inputs of the model (one `[B, 3, S, S]` tensor per camera).
    pub fn prefix_inputs(&self) -> Result<PrefixInputs> {
        let cams = self.images.dim(1)?;
        let images = (0..cams)
            .map(|c| self.images.narrow(1, c, 1)?.squeeze(1))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(PrefixInputs {
            images,
            image_masks: self.image_masks.clone(),
            lang_tokens: self.lang_tokens.clone(),
            lang_masks: self.lang_masks.clone(),
        })
    }
}

/// Where batches come from (a LeRobot dataset reader, a fixture). The position makes a run
/// resumable: after `seek(p)` the source yields what it yielded after `position() == p`.
pub trait BatchSource {
    fn next_batch(&mut self) -> Result<Batch>;
    /// Batches handed out so far (or any position the source can return to).
    fn position(&self) -> u64;
    fn seek(&mut self, position: u64) -> Result<()>;
}
