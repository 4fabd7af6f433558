//! Which rows a sample reads: LeRobot's `delta_timestamps` → frame offsets
//! (`check_delta_timestamps`, `get_delta_indices` in `src/lerobot/datasets/utils.py`) and the
//! clamped query rows with their padding mask (`LeRobotDataset._get_query_indices`).

use crate::error::{DatasetError, Result};

/// LeRobot's default `tolerance_s` (`LeRobotDataset.__init__`, `TrainPipelineConfig`).
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;

/// PI0's action chunk: `delta_timestamps = {"action": [i / fps for i in range(H)]}`
/// (`resolve_delta_timestamps` with `action_delta_indices = range(chunk_size)`).
pub fn chunk_delta_timestamps(horizon: usize, fps: f64) -> Vec<f64> {
    (0..horizon).map(|i| i as f64 / fps).collect()
}

/// Frame offsets `round(ts·fps)`, after checking `|ts·fps − round(ts·fps)| / fps ≤ tolerance_s`.
pub fn delta_indices(
    key: &str,
    delta_timestamps: &[f64],
    fps: f64,
    tolerance_s: f64,
) -> Result<Vec<i64>> {
    delta_timestamps
        .iter()
        .map(|&ts| {
            let frames = ts * fps;
            let rounded = frames.round();
            if !frames.is_finite() || (frames - rounded).abs() / fps > tolerance_s {
                return Err(DatasetError::DeltaTimestamp {
                    key: key.to_owned(),
                    delta: ts,
                    fps,
                    tolerance_s,
                });
            }
            Ok(rounded as i64)
        })
        .collect()
}

/// Query rows of one key for the frame at global index `abs_idx` of an episode spanning the
/// global rows `[ep_from, ep_to)`: `clamp(abs_idx + δ, ep_from, ep_to − 1)`, so the first or
/// last frame is repeated, and `is_pad = abs_idx + δ ∉ [ep_from, ep_to)`.
pub fn query_indices(
    abs_idx: i64,
    ep_from: i64,
    ep_to: i64,
    deltas: &[i64],
) -> (Vec<i64>, Vec<bool>) {
    deltas
        .iter()
        .map(|&d| {
            let q = abs_idx + d;
            (q.clamp(ep_from, ep_to - 1), q < ep_from || q >= ep_to)
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_at_episode_end_repeats_last_frame() {
        // The example from lerobot 0.6.1: frame 3 of a 6-frame episode, chunk of 5.
        let d = delta_indices(
            "action",
            &chunk_delta_timestamps(5, 10.0),
            10.0,
            DEFAULT_TOLERANCE_S,
        )
        .unwrap();
        assert_eq!(d, vec![0, 1, 2, 3, 4]);
        let (q, pad) = query_indices(3, 0, 6, &d);
        assert_eq!(q, vec![3, 4, 5, 5, 5]);
        assert_eq!(pad, vec![false, false, false, true, true]);
    }

    #[test]
    fn negative_deltas_repeat_first_frame() {
        let (q, pad) = query_indices(11, 10, 20, &[-2, -1, 0]);
        assert_eq!(q, vec![10, 10, 11]);
        assert_eq!(pad, vec![true, false, false]);
    }

    #[test]
    fn off_grid_delta_is_rejected() {
        let e = delta_indices("action", &[0.0, 0.105], 10.0, DEFAULT_TOLERANCE_S).unwrap_err();
        assert!(e.to_string().contains("0.105"), "{e}");
        // 1/30 s is a whole frame at 30 fps even in floating point.
        assert_eq!(
            delta_indices(
                "a",
                &chunk_delta_timestamps(4, 30.0),
                30.0,
                DEFAULT_TOLERANCE_S
            )
            .unwrap(),
            vec![0, 1, 2, 3]
        );
    }
}
