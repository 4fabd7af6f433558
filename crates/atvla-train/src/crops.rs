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

use atvla::data::image::{crop_and_resize, PixelBox, ResizePad, RgbImage};
use atvla::objective::grounding::{patch_mask, RegionTarget};
use atvla::objective::{Batch, BatchSource, CropBatch};
use atvla::policy::atvla::Observation;
use atvla::policy::{InvalidRollout, Selection};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::curriculum::{CropInput, CropSampler, CropSource};
use crate::error::{Result, TrainError};
use crate::trainer::step_seed;

/// Separates the crop draws' stream from the noise/time stream of [`step_seed`].
const CROP_STREAM: u64 = 0xA7C0_0C5E_EDC0_FFEE;

/// What a row brings for the crop branch: its original frames and where its region lies.
#[derive(Debug, Clone)]
pub struct RowRegion {
    /// Per model camera slot, the original frame (`None`: masked).
    pub frames: Vec<Option<RgbImage>>,
    /// The resize-with-pad geometry of the crop camera's frame.
    pub geom: ResizePad,
    /// `b_gt` in the crop camera's original pixels, when the frame is annotated.
    pub gt: Option<PixelBox>,
    /// The decisive detail inside the region (the sidecar's `detail_box`), same pixels.
    pub detail: Option<PixelBox>,
    /// Normalised, unpadded state and the task (the deployed path's observation).
    pub state: Vec<f32>,
    pub prompt: String,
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
    /// Counts one sample: `source` as drawn, a ground-truth draw on a frame without a box as
    /// `no_box` (base-only).
    fn add(&mut self, source: CropSource, has_box: bool) {
        match source {
            CropSource::GroundTruth if !has_box => self.no_box += 1,
            CropSource::GroundTruth => self.ground_truth += 1,
            CropSource::Rollout => self.rollout += 1,
            CropSource::BaseOnlyInvalidRollout => self.invalid_rollout += 1,
            CropSource::Dropped => self.dropped += 1,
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

/// Builds each batch's crop segment and region targets.
#[derive(Debug, Clone)]
pub struct CropAssembler {
    pub crops: CropInput,
    /// The model camera slot the crops and boxes belong to.
    pub slot: usize,
    pub image_size: usize,
    pub grid: usize,
    pub patch: usize,
    pub seed: u64,
}

impl CropAssembler {
    /// The source of the sample at data position `position` (eq. crop-curriculum through
    /// [`CropSampler`], seeded by (seed, position) so a resumed run draws the same), asking
    /// `rollout_valid` only when the draw uses the rollout. `None` when the stage has no crops.
    pub fn draw(
        &self,
        position: u64,
        progress: f64,
        rollout_valid: &mut dyn FnMut() -> Result<bool>,
    ) -> Result<Option<CropSource>> {
        let Some((alpha, p_drop)) = self.crops.probabilities(progress) else {
            return Ok(None);
        };
        let mut sampler = CropSampler::new(step_seed(self.seed ^ CROP_STREAM, position));
        let mut failed = None;
        let source = sampler.draw(alpha, p_drop, || match rollout_valid() {
            Ok(v) => v,
            Err(e) => {
                failed = Some(e);
                false
            }
        });
        match failed {
            Some(e) => Err(e),
            None => Ok(Some(source)),
        }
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
        let mut rows = CropRows::with_capacity(regions.len(), px, self.grid, self.patch);
        let mut targets = Vec::with_capacity(regions.len());
        for (i, r) in regions.iter().enumerate() {
            let frame = self.crop_frame(r)?;
            targets.push(match r.gt {
                Some(b) => Some(self.target(frame, &r.geom, b)?),
                None => None,
            });
            let (drawn, chosen) = self.draw_row(r, first + i as u64, progress, locate)?;
            let Some(source) = drawn else {
                continue;
            };
            counts.add(source, r.gt.is_some());
            // The detail is in the annotated camera's pixels: a rollout crop of another view
            // has no target.
            let detail = match (source, chosen) {
                (CropSource::Rollout, Some((view, _, _))) if view != self.slot => None,
                _ => r.detail,
            };
            rows.push(row_crop(source, r, frame, chosen)?, detail)?;
        }
        let crop = match self.crops {
            CropInput::None => None,
            _ => Some(CropBatch {
                images: Tensor::from_vec(rows.images, (regions.len(), 3, px, px), device)?,
                boxes: rows.boxes,
                present: rows.present,
                camera: self.slot,
                detail: rows.detail,
            }),
        };
        Ok((crop, targets, counts))
    }

    /// The crop camera's original frame of row `r`.
    fn crop_frame<'r>(&self, r: &'r RowRegion) -> Result<&'r RgbImage> {
        r.frames
            .get(self.slot)
            .and_then(Option::as_ref)
            .ok_or_else(|| {
                TrainError::Mismatch(format!(
                    "the crop camera (slot {}) has no frame in this sample",
                    self.slot
                ))
            })
    }

    /// Row `r`'s draw at data position `position` ([`Self::draw`]), and where a valid rollout
    /// cropped when the draw ran `locate`.
    fn draw_row(
        &self,
        r: &RowRegion,
        position: u64,
        progress: f64,
        locate: &mut dyn FnMut(
            &Observation,
        ) -> Result<std::result::Result<Selection, InvalidRollout>>,
    ) -> Result<(Option<CropSource>, Option<RolloutCrop>)> {
        let mut chosen: Option<RolloutCrop> = None;
        let drawn = self.draw(position, progress, &mut || {
            let obs = Observation {
                images: r.frames.clone(),
                state: r.state.clone(),
                prompt: r.prompt.clone(),
                crop: None,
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
        Ok((drawn, chosen))
    }

    /// `b_gt`'s region target: `Ω` in the model-input frame, the box normalised by the frame.
    fn target(&self, frame: &RgbImage, geom: &ResizePad, b: PixelBox) -> Result<RegionTarget> {
        let inside = patch_mask(&b.to_input(geom), self.grid, self.patch)?;
        Ok(RegionTarget {
            camera: self.slot,
            inside,
            box_normalized: b.normalized(frame.width, frame.height),
        })
    }
}

/// A valid rollout's crop: the view, the box in its original pixels, the normalised box.
type RolloutCrop = (usize, PixelBox, [f32; 4]);

/// The image a row's crop is cut from, the box cut (original pixels) and the normalised box
/// the crop-position MLP reads; `None` takes the base-only path. A ground-truth crop is the
/// annotation padded and clipped as the window search pads its boxes; a rollout crop is the
/// deployed locate stage's, from whichever view it picked.
fn row_crop<'r>(
    source: CropSource,
    r: &'r RowRegion,
    frame: &'r RgbImage,
    chosen: Option<RolloutCrop>,
) -> Result<Option<(&'r RgbImage, PixelBox, [f32; 4])>> {
    Ok(match source {
        CropSource::GroundTruth => r.gt.map(|b| {
            let padded = b.pad_clip(frame.width, frame.height);
            (frame, padded, padded.normalized(frame.width, frame.height))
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
    })
}

/// The crop segment's rows as they are assembled: `[3, S, S]` images back to back, the
/// normalised boxes, the presence flags, the detail's `Ω` over the crop's patches.
struct CropRows {
    images: Vec<f32>,
    boxes: Vec<[f32; 4]>,
    present: Vec<bool>,
    detail: Vec<Option<Vec<bool>>>,
    px: usize,
    grid: usize,
    patch: usize,
}

impl CropRows {
    fn with_capacity(rows: usize, px: usize, grid: usize, patch: usize) -> Self {
        Self {
            images: Vec::with_capacity(rows * 3 * px * px),
            boxes: Vec::with_capacity(rows),
            present: Vec::with_capacity(rows),
            detail: Vec::with_capacity(rows),
            px,
            grid,
            patch,
        }
    }

    /// Appends one row: `crop`'s box cut from its image and resized to `px × px` (with where
    /// `detail` falls in it), or zeros marked absent.
    fn push(
        &mut self,
        crop: Option<(&RgbImage, PixelBox, [f32; 4])>,
        detail: Option<PixelBox>,
    ) -> Result<()> {
        let px = self.px;
        match crop {
            Some((frame, b, norm)) => {
                let img = crop_and_resize(frame, b, px)
                    .map_err(|e| TrainError::Mismatch(format!("crop {b}: {e}")))?;
                self.images.extend_from_slice(&img.data);
                self.boxes.push(norm);
                self.present.push(true);
                self.detail.push(match detail {
                    Some(d) => detail_patches(d, b, self.grid, self.patch)?,
                    None => None,
                });
            }
            None => {
                self.images.extend(std::iter::repeat_n(0f32, 3 * px * px));
                self.boxes.push([0.0; 4]);
                self.present.push(false);
                self.detail.push(None);
            }
        }
        Ok(())
    }
}

/// `Ω` of the detail `d` over the patches of the crop cut at `crop` (both in the original
/// frame's pixels) and resized to `grid · patch` square, as [`crop_and_resize`] maps it
/// (`x' = (x − x1)·S/(x2 − x1)`); `None` when the detail's centre lies outside the crop.
pub fn detail_patches(
    d: PixelBox,
    crop: PixelBox,
    grid: usize,
    patch: usize,
) -> Result<Option<Vec<bool>>> {
    let side = (grid * patch) as f64;
    let (sx, sy) = (side / crop.width(), side / (crop.y2 - crop.y1));
    let inner = PixelBox::new(
        (d.x1 - crop.x1) * sx,
        (d.y1 - crop.y1) * sy,
        (d.x2 - crop.x1) * sx,
        (d.y2 - crop.y1) * sy,
    );
    let (cx, cy) = ((inner.x1 + inner.x2) / 2.0, (inner.y1 + inner.y2) / 2.0);
    if !(0.0..side).contains(&cx) || !(0.0..side).contains(&cy) {
        return Ok(None);
    }
    let clipped = inner.intersect(&PixelBox::new(0.0, 0.0, side, side));
    Ok(Some(patch_mask(&clipped, grid, patch)?))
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
    use crate::curriculum::CropCurriculum;

    fn asm(crops: CropInput) -> CropAssembler {
        CropAssembler {
            crops,
            slot: 0,
            image_size: 224,
            grid: 16,
            patch: 14,
            seed: 3,
        }
    }

    /// The draw of a position is a function of (seed, position): the same on a resumed run,
    /// whatever was drawn before; the rollout runs only for the samples that use it.
    #[test]
    fn draws_depend_on_the_position_alone() -> Result<()> {
        let a = asm(CropInput::Curriculum(CropCurriculum::paper()));
        let mut calls = 0u32;
        let mut valid = || -> Result<bool> {
            calls += 1;
            Ok(true)
        };
        let forward: Vec<_> = (0..200u64)
            .map(|p| a.draw(p, 0.8, &mut valid))
            .collect::<Result<_>>()?;
        let used = forward
            .iter()
            .filter(|s| **s == Some(CropSource::Rollout))
            .count() as u32;
        assert_eq!(calls, used);
        assert!(used > 0 && used < 200);
        let mut always = || -> Result<bool> { Ok(true) };
        for p in (0..200u64).rev() {
            assert_eq!(a.draw(p, 0.8, &mut always)?, forward[p as usize]);
        }
        // A failing rollout is an error, not an invalid crop.
        let mut broken = || -> Result<bool> { Err(TrainError::Config("boom".into())) };
        let errs = (0..200u64)
            .filter(|&p| a.draw(p, 1.0, &mut broken).is_err())
            .count();
        assert!(errs > 0);
        Ok(())
    }

    /// The detail's patch in the crop is where its pixels land after `crop_and_resize`: a dark
    /// square painted into a frame is found by brute force in the resized crop's patches.
    #[test]
    fn the_detail_lands_in_the_patch_the_resized_crop_shows_it() -> Result<()> {
        let (grid, patch, side) = (8, 28, 448);
        let window = PixelBox::new(100.0, 90.0, 268.0, 258.0);
        let crop = window.pad_clip(side, side);
        for (x, y) in [
            (150.0, 200.0),
            (180.0, 171.0),
            (110.0, 100.0),
            (250.0, 240.0),
        ] {
            let d = PixelBox::new(x - 3.0, y - 3.0, x + 3.0, y + 3.0);
            let mut frame = RgbImage {
                height: side,
                width: side,
                data: vec![200; side * side * 3],
            };
            for r in (y as usize - 3)..(y as usize + 3) {
                for c in (x as usize - 3)..(x as usize + 3) {
                    frame.data[(r * side + c) * 3..(r * side + c) * 3 + 3].fill(0);
                }
            }
            let img = crop_and_resize(&frame, crop, grid * patch)
                .map_err(|e| TrainError::Mismatch(e.to_string()))?;
            let s = grid * patch;
            // The patch holding the most darkness (channel 0, 1 − value).
            let dark = |p: usize| -> f64 {
                let (pr, pc) = (p / grid, p % grid);
                (0..patch * patch)
                    .map(|i| {
                        let (r, c) = (pr * patch + i / patch, pc * patch + i % patch);
                        1.0 - img.data[r * s + c] as f64
                    })
                    .sum()
            };
            let darkest = (0..grid * grid)
                .max_by(|&a, &b| dark(a).total_cmp(&dark(b)))
                .unwrap_or(0);
            let omega = detail_patches(d, crop, grid, patch)?.expect("the detail is in the crop");
            assert!(
                omega[darkest],
                "({x}, {y}): darkest patch {darkest}, Ω {omega:?}"
            );
            assert_eq!(omega.iter().filter(|&&m| m).count(), 1, "({x}, {y})");
        }
        // A detail whose centre is outside the crop has no Ω there.
        let far = PixelBox::new(300.0, 300.0, 306.0, 306.0);
        assert_eq!(detail_patches(far, crop, grid, patch)?, None);
        Ok(())
    }

    /// A detail target comes with a crop of the annotated camera only: the ground truth's, or a
    /// rollout's of that view; a rollout crop of another view has none.
    #[test]
    fn a_rollout_crop_of_another_view_has_no_detail_target() -> Result<()> {
        let a = CropAssembler {
            grid: 8,
            patch: 28,
            ..asm(CropInput::Curriculum(CropCurriculum {
                ramp_start: 0.0,
                ramp_end: 1e-9,
                alpha_max: 1.0,
                p_drop_max: 0.0,
            }))
        };
        let frame = RgbImage {
            height: 448,
            width: 448,
            data: vec![120; 448 * 448 * 3],
        };
        let window = PixelBox::new(100.0, 100.0, 268.0, 268.0);
        let region = RowRegion {
            frames: vec![Some(frame.clone()), Some(frame)],
            geom: ResizePad::new(448, 448, 224, 224)
                .map_err(|e| TrainError::Mismatch(e.to_string()))?,
            gt: Some(window),
            detail: Some(PixelBox::new(180.0, 180.0, 186.0, 186.0)),
            state: vec![0.0; 4],
            prompt: "press".into(),
        };
        let detail_for_view = |view: usize| -> Result<Option<Vec<bool>>> {
            let mut locate =
                |_: &Observation| -> Result<std::result::Result<Selection, InvalidRollout>> {
                    Ok(Ok(Selection {
                        camera: view,
                        box_original: window.pad_clip(448, 448),
                        box_input: window,
                        box_normalized: window.normalized(448, 448),
                        score: None,
                    }))
                };
            let (crop, _, counts) = a.assemble(&[&region], 0, 1.0, &mut locate, &Device::Cpu)?;
            assert_eq!(counts.rollout, 1);
            Ok(crop.map(|c| c.detail[0].clone()).unwrap_or(None))
        };
        assert!(detail_for_view(0)?.is_some(), "the annotated view's crop");
        assert_eq!(detail_for_view(1)?, None, "another view's crop");
        Ok(())
    }

    #[test]
    fn ground_truth_stage_and_missing_boxes() -> Result<()> {
        let a = asm(CropInput::GroundTruth);
        let mut never = || -> Result<bool> { panic!("no rollout in a ground-truth stage") };
        assert_eq!(a.draw(0, 0.5, &mut never)?, Some(CropSource::GroundTruth));
        assert_eq!(asm(CropInput::None).draw(0, 0.5, &mut never)?, None);
        let mut c = CropCounts::default();
        c.add(CropSource::GroundTruth, false);
        c.add(CropSource::GroundTruth, true);
        c.add(CropSource::BaseOnlyInvalidRollout, true);
        assert_eq!((c.no_box, c.ground_truth, c.invalid_rollout), (1, 1, 1));
        Ok(())
    }
}
