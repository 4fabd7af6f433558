//! π0's attention mask and position rules (openpi `make_attn_mask` in
//! `src/openpi/models/pi0.py`; LeRobot `make_att_2d_masks`), as small pure host functions.
//!
//! Mask rule (prefix-LM, from big_vision): with `c = cumsum(ar)`,
//! `attend[q, k] = c[k] ≤ c[q] ∧ valid[q] ∧ valid[k]`. Positions are `cumsum(valid) − 1`.

use candle_core::{Device, Result, Tensor};

/// The reference's finite "minus infinity" (`OPENPI_ATTENTION_MASK_VALUE`): a fully masked row
/// softmaxes to uniform, exactly like LeRobot/openpi.
pub const BIG_NEG: f32 = -2.381_976_3e38;

/// Boolean `[Sq][Sk]` mask of one sequence given its `valid` and `ar` flags (same tokens as
/// queries and keys).
pub fn make_att_2d(valid: &[bool], ar: &[u8]) -> Vec<Vec<bool>> {
    let c = cumsum(ar);
    (0..valid.len())
        .map(|q| {
            (0..valid.len())
                .map(|k| c[k] <= c[q] && valid[q] && valid[k])
                .collect()
        })
        .collect()
}

fn cumsum(ar: &[u8]) -> Vec<u32> {
    let mut acc = 0u32;
    ar.iter()
        .map(|&a| {
            acc += a as u32;
            acc
        })
        .collect()
}

/// `cumsum(valid) − 1` starting from `offset` valid tokens already in the sequence.
pub fn positions(valid: &[bool], offset: usize) -> Vec<i64> {
    let mut acc = offset as i64;
    valid
        .iter()
        .map(|&v| {
            acc += v as i64;
            acc - 1
        })
        .collect()
}

/// Additive mask `[B, 1, Sq, Sk]` from boolean rows `[B][Sq][Sk]`.
pub fn additive(mask: &[Vec<Vec<bool>>], device: &Device) -> Result<Tensor> {
    let b = mask.len();
    let sq = mask.first().map(|m| m.len()).unwrap_or(0);
    let sk = mask
        .first()
        .and_then(|m| m.first())
        .map(|r| r.len())
        .unwrap_or(0);
    let mut data = Vec::with_capacity(b * sq * sk);
    for m in mask {
        for row in m {
            data.extend(row.iter().map(|&a| if a { 0.0f32 } else { BIG_NEG }));
        }
    }
    Tensor::from_vec(data, (b, 1, sq, sk), device)
}

/// Rows of new tokens that follow a cached block: they see the cached block's valid tokens
/// (`past_valid`) and each other by the prefix-LM rule over their own `valid`/`ar`.
/// The cached tokens never see the new ones (the cache is reused as is).
pub fn block_after_cache(past_valid: &[bool], valid: &[bool], ar: &[u8]) -> Vec<Vec<bool>> {
    let own = make_att_2d(valid, ar);
    own.into_iter()
        .enumerate()
        .map(|(q, row)| {
            let mut r: Vec<bool> = past_valid.iter().map(|&p| p && valid[q]).collect();
            r.extend(row);
            r
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefix_lm_rule() {
        // prefix (2 tokens, second invalid) + state (ar 1) + two actions (ar 1, 0)
        let valid = [true, false, true, true, true];
        let ar = [0, 0, 1, 1, 0];
        let m = make_att_2d(&valid, &ar);
        assert_eq!(m[0], vec![true, false, false, false, false]);
        assert_eq!(m[1], vec![false; 5]);
        assert_eq!(m[2], vec![true, false, true, false, false]);
        assert_eq!(m[3], vec![true, false, true, true, true]);
        assert_eq!(m[4], vec![true, false, true, true, true]);
    }

    #[test]
    fn positions_skip_invalid() {
        assert_eq!(positions(&[true, false, true, true], 0), vec![0, 0, 1, 2]);
        assert_eq!(positions(&[true, true], 5), vec![5, 6]);
    }

    #[test]
    fn cached_block_equals_joint_mask() {
        let pv = [true, false, true];
        let sv = [true, true, true];
        let sar = [1, 1, 0];
        let joint_valid: Vec<bool> = pv.iter().chain(sv.iter()).copied().collect();
        let joint_ar: Vec<u8> = [0, 0, 0].iter().chain(sar.iter()).copied().collect();
        let joint = make_att_2d(&joint_valid, &joint_ar);
        let block = block_after_cache(&pv, &sv, &sar);
        for q in 0..3 {
            assert_eq!(block[q], joint[3 + q]);
        }
    }
}
