//! AtVLA's crop inputs in training (Appendix "Training Paradigm"): per sample, a ground-truth
//! crop from the box sidecar, a rollout crop from the deployed locate stage on the current
//! weights, or none (crop dropout, an invalid rollout), drawn by eq. crop-curriculum; and the
//! sample's task-relevant region `b_gt` for `L_ag` and `L_cp`.
//!
//! Crops are cut from the original frame (not the 224 model input), padded by 10 % of the side
//! on each side and clipped to the image as the window search pads its boxes (Appendix
//! "Contrastive Window Search"), then resized to the model's input: ground-truth and rollout
//! crops are the same kind of image. `Ω(b_gt)` and the box target use the unpadded annotation.
//!
//! Every draw comes from a generator seeded by (run seed, the sample's data position), so a
//! resumed run makes the same choices; rollout crops depend on the weights, which a resume
//! restores bit for bit.

use atvla::data::image::{crop_and_resize, ImageU8, PixelBox, ResizePad};
use atvla::policy::atvla::Observation;
use atvla::policy::{InvalidRollout, Selection};
use atvla::train::grounding::{patch_mask, RegionTarget};
use atvla::train::{Batch, BatchSource, CropBatch};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::config::CropsConfig;
use crate::error::{Result, TrainError};
use crate::trainer::step_seed;

/// Fraction of the side added on each side of a ground-truth box before cropping: the window
/// search's padding (Appendix "Contrastive Window Search").
pub const GT_PADDING: f64 = 0.1;

/// Separates the crop draws' stream from the noise/time stream of [`step_seed`].
const CROP_STREAM: u64 = 0xA7C0_0C5E_EDC0_FFEE;

/// What a row brings for the crop branch: its original frames and where its region lies.
#[derive(Debug, Clone)]
pub struct RowRegion {
    /// Per model camera slot, the original frame (`None`: masked).
    pub frames: Vec<Option<ImageU8>>,
    /// The resize-with-pad geometry of the crop camera's frame.
    pub geom: ResizePad,
    /// `b_gt` in the crop camera's original pixels, when the frame is annotated.
    pub gt: Option<PixelBox>,
    /// Normalised, unpadded state and the task (the deployed path's observation).
    pub state: Vec<f32>,
    pub prompt: String,
}

/// Where one sample's crop came from (eq. crop-curriculum's three cases, plus no annotation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CropSource {
    GroundTruth,
    Rollout,
    /// `u < α` and the rollout was invalid: base-only, never a ground-truth fallback.
    InvalidRollout,
    /// Crop dropout: the whole crop segment removed.
    Dropped,
    /// No box for this frame and a ground-truth crop was drawn: base-only.
    NoBox,
}

/// How many samples of a step took each source.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CropCounts {
    pub ground_truth: u32,
    pub rollout: u32,
    pub invalid_rollout: u32,
    pub dropped: u32,
    pub no_box: u32,
}

impl CropCounts {
    fn add(&mut self, s: CropSource) {
        match s {
            CropSource::GroundTruth => self.ground_truth += 1,
            CropSource::Rollout => self.rollout += 1,
            CropSource::InvalidRollout => self.invalid_rollout += 1,
            CropSource::Dropped => self.dropped += 1,
            CropSource::NoBox => self.no_box += 1,
        }
    }

    pub fn merge(&mut self, o: &CropCounts) {
        self.ground_truth += o.ground_truth;
        self.rollout += o.rollout;
        self.invalid_rollout += o.invalid_rollout;
        self.dropped += o.dropped;
        self.no_box += o.no_box;
    }
}

/// `(α, p_drop)` at `progress ∈ [0, 1]` of the stage (eq. crop-curriculum): 0 before
/// `ramp_start`, linear to their maxima at `ramp_end`, then constant.
pub fn schedule(cfg: &CropsConfig, progress: f64) -> (f64, f64) {
    match *cfg {
        CropsConfig::None => (0.0, 0.0),
        CropsConfig::GroundTruth => (0.0, 0.0),
        CropsConfig::Curriculum {
            ramp_start,
            ramp_end,
            alpha_max,
            p_drop_max,
        } => {
            let r = ((progress - ramp_start) / (ramp_end - ramp_start)).clamp(0.0, 1.0);
            (alpha_max * r, p_drop_max * r)
        }
    }
}

/// Builds each batch's crop segment and region targets.
#[derive(Debug, Clone)]
pub struct CropAssembler {
    pub crops: CropsConfig,
    /// The model camera slot the crops and boxes belong to.
    pub slot: usize,
    pub image_size: usize,
    pub grid: usize,
    pub patch: usize,
    pub seed: u64,
}

impl CropAssembler {
    /// The source of the sample at data position `position` (eq. crop-curriculum), asking
    /// `rollout_valid` only when the draw selects a rollout crop.
    pub fn draw(
        &self,
        position: u64,
        progress: f64,
        has_box: bool,
        rollout_valid: &mut dyn FnMut() -> Result<bool>,
    ) -> Result<CropSource> {
        let mut rng =
            rand::rngs::StdRng::seed_from_u64(step_seed(self.seed ^ CROP_STREAM, position));
        let (u_drop, u): (f64, f64) = (rng.random(), rng.random());
        let gt = if has_box {
            CropSource::GroundTruth
        } else {
            CropSource::NoBox
        };
        Ok(match self.crops {
            CropsConfig::None => CropSource::Dropped,
            CropsConfig::GroundTruth => gt,
            CropsConfig::Curriculum { .. } => {
                let (alpha, p_drop) = schedule(&self.crops, progress);
                if u_drop < p_drop {
                    CropSource::Dropped
                } else if u < alpha {
                    if rollout_valid()? {
                        CropSource::Rollout
                    } else {
                        CropSource::InvalidRollout
                    }
                } else {
                    gt
                }
            }
        })
    }

    /// The crop segment (`None` when the stage has no crops) and the per-row regions of
    /// `regions` (rows at data positions `first..`), with how many rows took each source (none
    /// counted when the stage has no crops).
    /// `locate` runs the deployed locate stage on the current weights.
    pub fn assemble(
        &self,
        regions: &[&RowRegion],
        first: u64,
        progress: f64,
        locate: &mut dyn FnMut(
            &Observation,
        ) -> Result<std::result::Result<Selection, InvalidRollout>>,
        device: &Device,
    ) -> Result<(Option<CropBatch>, Vec<Option<RegionTarget>>, CropCounts)> {
        let px = self.image_size;
        let mut counts = CropCounts::default();
        let mut images = Vec::with_capacity(regions.len() * 3 * px * px);
        let mut boxes = Vec::with_capacity(regions.len());
        let mut present = Vec::with_capacity(regions.len());
        let mut targets = Vec::with_capacity(regions.len());
        for (i, r) in regions.iter().enumerate() {
            let frame = r
                .frames
                .get(self.slot)
                .and_then(Option::as_ref)
                .ok_or_else(|| {
                    TrainError::Mismatch(format!(
                        "the crop camera (slot {}) has no frame in this sample",
                        self.slot
                    ))
                })?;
            targets.push(match r.gt {
                Some(b) => Some(self.target(frame, &r.geom, b)?),
                None => None,
            });
            if self.crops == CropsConfig::None {
                continue;
            }
            // (view, box in its original pixels, normalised box) of a valid rollout.
            let mut chosen: Option<(usize, PixelBox, [f32; 4])> = None;
            let source = self.draw(first + i as u64, progress, r.gt.is_some(), &mut || {
                let obs = Observation {
                    images: r.frames.clone(),
                    state: r.state.clone(),
                    prompt: r.prompt.clone(),
                    external_box: None,
                    crop_camera: self.slot,
                };
                // Any view the window search picks, as at deployment (one crop per step).
                Ok(match locate(&obs)? {
                    Ok(sel) => {
                        chosen = Some((sel.camera, sel.box_original, sel.box_normalized));
                        true
                    }
                    Err(_) => false,
                })
            })?;
            counts.add(source);
            let crop = match source {
                CropSource::GroundTruth => r.gt.map(|b| {
                    let padded = pad_clip(b, frame.w, frame.h);
                    (frame, padded, padded.normalized(frame.w, frame.h))
                }),
                CropSource::Rollout => match chosen {
                    Some((view, b, norm)) => {
                        let f = r.frames.get(view).and_then(Option::as_ref).ok_or_else(|| {
                            TrainError::Mismatch(format!(
                                "the rollout cropped view {view}, which has no frame"
                            ))
                        })?;
                        Some((f, b, norm))
                    }
                    None => None,
                },
                _ => None,
            };
            match crop {
                Some((frame, b, norm)) => {
                    let img = crop_and_resize(frame, b, px)
                        .map_err(|e| TrainError::Mismatch(format!("crop {b}: {e}")))?;
                    images.extend_from_slice(&img.data);
                    boxes.push(norm);
                    present.push(true);
                }
                None => {
                    images.extend(std::iter::repeat_n(0f32, 3 * px * px));
                    boxes.push([0.0; 4]);
                    present.push(false);
                }
            }
        }
        let crop = match self.crops {
            CropsConfig::None => None,
            _ => Some(CropBatch {
                images: Tensor::from_vec(images, (regions.len(), 3, px, px), device)?,
                boxes,
                present,
                camera: self.slot,
            }),
        };
        Ok((crop, targets, counts))
    }

    /// `b_gt`'s region target: `Ω` in the model-input frame, the box normalised by the frame.
    fn target(&self, frame: &ImageU8, geom: &ResizePad, b: PixelBox) -> Result<RegionTarget> {
        let inside = patch_mask(&b.to_input(geom), self.grid, self.patch)?;
        Ok(RegionTarget {
            camera: self.slot,
            inside,
            box_normalized: b.normalized(frame.w, frame.h),
        })
    }
}

/// `b` grown by [`GT_PADDING`] of its side on each side, clipped to the `w × h` image.
pub fn pad_clip(b: PixelBox, w: usize, h: usize) -> PixelBox {
    let (mx, my) = (b.width() * GT_PADDING, b.height() * GT_PADDING);
    PixelBox::new(b.x1 - mx, b.y1 - my, b.x2 + mx, b.y2 + my).intersect(&PixelBox::image(w, h))
}

/// An update's micro-batches, prepared before the step (their crops need the model), handed
/// to `train_step` as a [`BatchSource`].
#[derive(Default)]
pub struct ReadyBatches {
    batches: std::collections::VecDeque<(u64, Batch)>,
    end: u64,
}

impl ReadyBatches {
    /// Adds a batch read at data position `at`; `end` is the position after it.
    pub fn push(&mut self, at: u64, batch: Batch, end: u64) {
        self.batches.push_back((at, batch));
        self.end = end;
    }
}

impl BatchSource for ReadyBatches {
    fn next_batch(&mut self) -> atvla::Result<Batch> {
        self.batches
            .pop_front()
            .map(|(_, b)| b)
            .ok_or_else(|| atvla::Error::Internal("no prepared micro-batch left".into()))
    }

    fn position(&self) -> u64 {
        self.batches.front().map_or(self.end, |(p, _)| *p)
    }

    fn seek(&mut self, _position: u64) -> atvla::Result<()> {
        Err(atvla::Error::Internal(
            "prepared micro-batches cannot seek; seek the dataset source".into(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curriculum() -> CropsConfig {
        CropsConfig::Curriculum {
            ramp_start: 0.4,
            ramp_end: 0.9,
            alpha_max: 1.0,
            p_drop_max: 0.3,
        }
    }

    #[test]
    fn alpha_and_p_drop_at_the_papers_milestones() {
        let c = curriculum();
        for (p, a, d) in [
            (0.0, 0.0, 0.0),
            (0.4, 0.0, 0.0),
            (0.65, 0.5, 0.15),
            (0.9, 1.0, 0.3),
            (1.0, 1.0, 0.3),
        ] {
            let (alpha, p_drop) = schedule(&c, p);
            assert!(
                (alpha - a).abs() < 1e-12 && (p_drop - d).abs() < 1e-12,
                "{p}"
            );
        }
    }

    fn asm(crops: CropsConfig) -> CropAssembler {
        CropAssembler {
            crops,
            slot: 0,
            image_size: 224,
            grid: 16,
            patch: 14,
            seed: 3,
        }
    }

    /// Over many positions the sources follow eq. crop-curriculum: P(drop) = p_drop,
    /// P(rollout) = (1 − p_drop)·α·v, P(invalid) = (1 − p_drop)·α·(1 − v),
    /// P(gt) = (1 − p_drop)(1 − α), with v the rollout validity rate; an invalid rollout never
    /// becomes a ground-truth crop. Bound: 5 binomial standard deviations.
    #[test]
    fn sources_follow_the_crop_curriculum() -> Result<()> {
        let n = 100_000u64;
        for (progress, v) in [(0.2, 0.5), (0.65, 0.7), (0.95, 0.4)] {
            let a = asm(curriculum());
            let (alpha, p_drop) = schedule(&a.crops, progress);
            let mut counts = CropCounts::default();
            let mut calls = 0u64;
            for pos in 0..n {
                // A validity that does not depend on the draw: a hash of the position.
                let valid = (step_seed(99, pos) as f64 / u64::MAX as f64) < v;
                let s = a.draw(pos, progress, true, &mut || {
                    calls += 1;
                    Ok(valid)
                })?;
                counts.add(s);
            }
            let check = |got: u32, p: f64, what: &str| {
                let sd = (n as f64 * p * (1.0 - p)).sqrt().max(1.0);
                let want = n as f64 * p;
                assert!(
                    (got as f64 - want).abs() <= 5.0 * sd,
                    "progress {progress}: {what} {got}, expected {want:.0} ± {:.0}",
                    5.0 * sd
                );
            };
            check(counts.dropped, p_drop, "dropped");
            check(counts.rollout, (1.0 - p_drop) * alpha * v, "rollout");
            check(
                counts.invalid_rollout,
                (1.0 - p_drop) * alpha * (1.0 - v),
                "invalid",
            );
            check(
                counts.ground_truth,
                (1.0 - p_drop) * (1.0 - alpha),
                "ground truth",
            );
            // The rollout runs only for the samples that drew it.
            assert_eq!(calls, (counts.rollout + counts.invalid_rollout) as u64);
        }
        Ok(())
    }

    #[test]
    fn ground_truth_stage_and_missing_boxes() -> Result<()> {
        let a = asm(CropsConfig::GroundTruth);
        let mut never = || -> Result<bool> { panic!("no rollout in a ground-truth stage") };
        assert_eq!(a.draw(0, 0.5, true, &mut never)?, CropSource::GroundTruth);
        assert_eq!(a.draw(1, 0.5, false, &mut never)?, CropSource::NoBox);
        // Early in the curriculum (α = 0, p_drop = 0) a sample without a box is base-only.
        let c = asm(curriculum());
        assert_eq!(c.draw(2, 0.1, false, &mut never)?, CropSource::NoBox);
        Ok(())
    }

    #[test]
    fn padding_clips_to_the_image() {
        let b = pad_clip(PixelBox::new(0.0, 10.0, 20.0, 30.0), 40, 32);
        assert_eq!(b.to_array(), [0.0, 8.0, 22.0, 32.0]);
    }
}
