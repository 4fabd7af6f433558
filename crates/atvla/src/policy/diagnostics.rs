//! What one policy call reports besides its actions: `U_t`, the gate decision, the crop or the
//! reason there was none, and the seconds of each phase (the measured side of the cost model,
//! [`crate::policy::cost`]).

use std::time::Instant;

use serde::Serialize;

use crate::data::image::ImageF32;
use crate::policy::atvla::Mode;
use crate::policy::invalid::InvalidRollout;
use crate::policy::locate::Selection;
use crate::policy::rollout::SaliencyMap;

/// Seconds per phase of one call.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PhaseTimes {
    /// Resize-with-pad, tokenisation, state padding.
    pub preprocess: f64,
    /// Vision tower, projector `Π` and text embedding of the base prefix (eq. `eq:base-prefix`).
    pub vision: f64,
    /// The prefix pass that fills the KV cache.
    pub prefill: f64,
    /// The K chunks over the cache, their mean and `U_t`.
    pub sampling: f64,
    /// Layer matrices, rollout and saliency maps.
    pub rollout: f64,
    /// Contrastive window search.
    pub search: f64,
    /// Crop from the original image and its encoding with `e_b`.
    pub crop_encode: f64,
    /// The crop segment prefilled onto the cache (eq. `eq:aug-prefix`).
    pub crop_prefill: f64,
    /// The refined chunk.
    pub refine: f64,
    /// The whole call.
    pub total: f64,
}

/// A phase of [`PhaseTimes`] (every field but `total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Preprocess,
    Vision,
    Prefill,
    Sampling,
    Rollout,
    Search,
    CropEncode,
    CropPrefill,
    Refine,
}

impl PhaseTimes {
    fn slot(&mut self, phase: Phase) -> &mut f64 {
        match phase {
            Phase::Preprocess => &mut self.preprocess,
            Phase::Vision => &mut self.vision,
            Phase::Prefill => &mut self.prefill,
            Phase::Sampling => &mut self.sampling,
            Phase::Rollout => &mut self.rollout,
            Phase::Search => &mut self.search,
            Phase::CropEncode => &mut self.crop_encode,
            Phase::CropPrefill => &mut self.crop_prefill,
            Phase::Refine => &mut self.refine,
        }
    }
}

/// Times closures into the named phases of one call, so the stages stay free of timing code.
#[derive(Debug)]
pub struct PhaseTimer {
    start: Instant,
    times: PhaseTimes,
}

impl PhaseTimer {
    /// Starts the clock of `total`.
    pub fn start() -> Self {
        Self {
            start: Instant::now(),
            times: PhaseTimes::default(),
        }
    }

    /// Runs `f`, adding its wall time to `phase` (also when it returns an error).
    pub fn time<T>(&mut self, phase: Phase, f: impl FnOnce() -> T) -> T {
        let t = Instant::now();
        let out = f();
        *self.times.slot(phase) += t.elapsed().as_secs_f64();
        out
    }

    /// The phase times, with `total` since [`Self::start`].
    pub fn finish(self) -> PhaseTimes {
        PhaseTimes {
            total: self.start.elapsed().as_secs_f64(),
            ..self.times
        }
    }
}

/// Everything one call decided, assembled once from the stage values.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Diagnostics {
    pub mode: Option<Mode>,
    /// `U_t` (eq. uncertainty), when K ≥ 2 samples were drawn.
    pub uncertainty: Option<f64>,
    pub tau: Option<f64>,
    /// Whether the gate fired (`U_t > τ` or `Gate::Always`), or an external box was given.
    pub fired: bool,
    /// Whether the returned chunk is the refined one.
    pub refined: bool,
    /// Why refinement was skipped after the gate fired (invalid rollout), if it was.
    pub invalid_reason: Option<InvalidRollout>,
    /// The crop that was chosen (camera, box in the original and in the 224 input, `b` of the
    /// crop-position MLP, window score), when the gate fired and a crop was found; its fields
    /// sit at the top level of the serialised diagnostics.
    #[serde(flatten)]
    pub crop: Option<Selection>,
    /// The base-path chunk when the refined one is returned (for threshold calibration).
    #[serde(skip)]
    pub base_actions: Option<Vec<f32>>,
    /// The first of the K base chunks when the refined one is returned: it was drawn with the
    /// noise the refined chunk reuses, so the two compare like for like (calibration reports
    /// both comparisons).
    #[serde(skip)]
    pub base_first_sample: Option<Vec<f32>>,
    /// Per present camera: (camera, 16×16 map), on request (`PolicyConfig::return_saliency`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub saliency: Option<Vec<(usize, SaliencyMap)>>,
    /// The crop exactly as it entered the vision tower, `[3, 224, 224]` in `[-1, 1]`, on request
    /// (`PolicyConfig::return_crop`).
    #[serde(skip)]
    pub crop_image: Option<ImageF32>,
    pub times: PhaseTimes,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timer_adds_into_the_named_phase_only() {
        let mut t = PhaseTimer::start();
        let v = t.time(Phase::Search, || {
            std::thread::sleep(std::time::Duration::from_millis(2));
            7
        });
        assert_eq!(v, 7);
        let r: Result<(), &str> = t.time(Phase::Search, || Err("failed stage"));
        assert!(r.is_err());
        let times = t.finish();
        assert!(times.search >= 0.002, "{times:?}");
        assert!(times.total >= times.search);
        let others = [
            times.preprocess,
            times.vision,
            times.prefill,
            times.sampling,
            times.rollout,
            times.crop_encode,
            times.crop_prefill,
            times.refine,
        ];
        assert!(others.iter().all(|&s| s == 0.0), "{times:?}");
    }

    #[test]
    fn boxes_and_reasons_keep_their_wire_shape() {
        use crate::data::image::PixelBox;
        let d = Diagnostics {
            crop: Some(Selection {
                camera: 1,
                box_original: PixelBox::new(1.0, 2.0, 3.5, 4.0),
                box_input: PixelBox::new(0.5, 1.0, 1.75, 2.0),
                box_normalized: [0.25, 0.5, 0.875, 1.0],
                score: Some(0.5),
            }),
            crop_image: Some(ImageF32 {
                h: 1,
                w: 1,
                data: vec![0.0; 3],
            }),
            ..Default::default()
        };
        let v = serde_json::to_value(&d).unwrap();
        assert_eq!(v["view"], 1);
        assert_eq!(v["box_original"], serde_json::json!([1.0, 2.0, 3.5, 4.0]));
        assert_eq!(v["box_input"], serde_json::json!([0.5, 1.0, 1.75, 2.0]));
        assert_eq!(
            v["box_normalized"],
            serde_json::json!([0.25, 0.5, 0.875, 1.0])
        );
        assert_eq!(v["window_score"], 0.5);
        assert!(v.get("crop").is_none() && v.get("crop_image").is_none());
        assert!(v.get("base_actions").is_none());

        let none = Diagnostics {
            invalid_reason: Some(InvalidRollout::NoFiniteCandidate),
            ..Default::default()
        };
        let v = serde_json::to_value(&none).unwrap();
        assert_eq!(v["invalid_reason"]["kind"], "no_finite_candidate");
        for k in [
            "view",
            "box_original",
            "box_input",
            "box_normalized",
            "window_score",
        ] {
            assert!(v.get(k).is_none(), "{k} without a crop");
        }
    }
}
