//! openpi `aloha_policy.py` with `adapt_to_pi=True`: joint flips and the gripper conversion between
//! ALOHA's linear space and pi0's angular space. Numerics in f64, like numpy.

const FLIP: [f64; 14] = [1., -1., -1., 1., 1., 1., 1., 1., -1., -1., 1., 1., 1., 1.];

/// Gripper dims of the 14-D state / action (left, right).
const GRIPPERS: [usize; 2] = [6, 13];

fn normalize(x: f64, lo: f64, hi: f64) -> f64 {
    (x - lo) / (hi - lo)
}

fn unnormalize(x: f64, lo: f64, hi: f64) -> f64 {
    x * (hi - lo) + lo
}

/// `_gripper_to_angular`: ALOHA's linear gripper position → pi0's normalised angular space.
pub fn gripper_to_angular(value: f64) -> f64 {
    let v = unnormalize(value, 0.01844, 0.05800);
    let (arm_length, horn_radius) = (0.036f64, 0.022f64);
    let r = ((horn_radius.powi(2) + v.powi(2) - arm_length.powi(2)) / (2.0 * horn_radius * v))
        .clamp(-1.0, 1.0);
    normalize(r.asin(), 0.5476, 1.6296)
}

/// `_gripper_from_angular`: pi0 gripper → ALOHA gripper joint range.
pub fn gripper_from_angular(value: f64) -> f64 {
    normalize(value + 0.5476, -0.6213, 1.4910)
}

/// `_decode_state` on a 14-D state.
pub fn decode_state(state: &mut [f64]) {
    for (x, f) in state.iter_mut().zip(FLIP) {
        *x *= f;
    }
    for i in GRIPPERS {
        state[i] = gripper_to_angular(state[i]);
    }
}

/// `_encode_actions` on one 14-D action row.
pub fn encode_actions(row: &mut [f64]) {
    for (x, f) in row.iter_mut().zip(FLIP) {
        *x *= f;
    }
    for i in GRIPPERS {
        row[i] = gripper_from_angular(row[i]);
    }
}

/// `_gripper_from_angular_inv`: the exact inverse of [`gripper_from_angular`].
pub fn gripper_from_angular_inv(value: f64) -> f64 {
    unnormalize(value, -0.6213, 1.4910) - 0.5476
}

/// `_encode_actions_inv` on one 14-D action row: a recorded ALOHA action → pi0's space (training).
pub fn encode_actions_inv(row: &mut [f64]) {
    for (x, f) in row.iter_mut().zip(FLIP) {
        *x *= f;
    }
    for i in GRIPPERS {
        row[i] = gripper_from_angular_inv(row[i]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_actions_inv_inverts_encode_actions() {
        let orig: Vec<f64> = (0..14).map(|i| 0.1 * i as f64 - 0.4).collect();
        let mut row = orig.clone();
        encode_actions_inv(&mut row);
        encode_actions(&mut row);
        for (a, b) in row.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-12, "{row:?}");
        }
    }

    #[test]
    fn gripper_conversions_match_openpi() {
        // Reference values computed with numpy from openpi's _gripper_to_angular(0.5) and
        // _gripper_from_angular(0.0).
        assert!((gripper_to_angular(0.5) - -0.1400559217021429).abs() < 1e-12);
        assert!((gripper_from_angular(0.0) - 0.5533778345878898).abs() < 1e-12);
    }

    #[test]
    fn flips_joints_1_2_8_9() {
        let mut s = [0.1; 14];
        decode_state(&mut s);
        assert_eq!(s[1], -0.1);
        assert_eq!(s[3], 0.1);
        assert_eq!(s[9], -0.1);
        assert!((s[6] - gripper_to_angular(0.1)).abs() < 1e-15);
    }
}
