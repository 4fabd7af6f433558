//! Action-conditioned attention grounding, `L_ag` (Appendix "Training Paradigm", eq. ag-loss):
//!
//! `L_ag = −log( (Σ_{p ∈ Ω(b_gt)} A_p + ε) / (Σ_p A_p + ε) )`.
//!
//! # What `A_p` is
//!
//! `A_p` is the quantity the inference rollout localises with ([`crate::policy::rollout`]), so that
//! the loss trains the very map the window search reads:
//!
//! - **layers**: all joint layers, combined by attention rollout, `M_roll = M̃_L ⋯ M̃_1` with
//!   `M̃_l = RowNorm(I + M_l)` (eqs. rollout-layer-app, rollout-app);
//! - **heads**: `M_l` is the mean over heads of layer `l`'s attention probabilities;
//! - **action tokens**: the mean over the first `h` action-token rows of `M_roll` (the near-term
//!   actions, `h` = the commands executed before the next query), state token excluded;
//! - **patches**: the base-image patch columns of the camera the box belongs to; registers,
//!   text, state and crop columns are not in the sum (neither in Ω nor in the denominator);
//! - **denoising time**: the flow-matching sample's own `t` (one joint forward gives both
//!   losses). Inference averages the suffix rows over the Euler steps `Q = {3, 6, 9}` instead;
//!   training sees every `t ∈ (0, 1)` over the run, which covers those steps' times.
//!
//! The rollout is formed over the full sequence, padding included: a valid query gives a masked
//! key exactly zero probability, so rollout mass never reaches a padded token and the result
//! equals inference's, which drops those tokens first (tested against
//! [`crate::policy::rollout::rollout_rows`]). With a crop segment in the sequence, the base
//! patches' share is measured in that same forward; the inference rollout runs on the base path.
//!
//! `Ω(b_gt)` is the set of patches whose centre lies inside the box, in the model-input frame.
//! A box smaller than a patch may contain no centre; then `Ω` is the patch holding the box's
//! centre, so that every annotated sample carries a target.

use std::ops::Range;

use candle_core::{DType, Device, Tensor};

use crate::data::image::PixelBox;
use crate::error::{Error, Result};

/// `ε` of eq. ag-loss (the rollout's minimum-mass threshold, Appendix "Invalid Rollout
/// Handling", uses the same value).
pub const AG_EPS: f64 = 1e-6;

/// One sample's task-relevant region `b_gt`: the view it lies in, `Ω(b_gt)` over that view's
/// `grid²` patches (row-major, SigLIP's raster order) for `L_ag`, and the box normalised by the
/// view's original frame for `L_cp` ([`crate::model::box_head`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RegionTarget {
    /// Camera index (as in [`crate::model::PrefixLayout::views`]).
    pub camera: usize,
    pub inside: Vec<bool>,
    /// `(x1/W, y1/H, x2/W, y2/H)` of `b_gt` in the camera's original `W × H` frame.
    pub box_normalized: [f32; 4],
}

/// `Ω(b)`: the patches of a `grid × grid` layout (`patch` pixels each) whose centre lies in
/// `b` (model-input frame, edges included); the patch under the box's centre when none does.
pub fn patch_mask(b: &PixelBox, grid: usize, patch: usize) -> Result<Vec<bool>> {
    if !b.is_finite() || !b.is_proper() {
        return Err(Error::input(format!(
            "grounding box {:?} is not a proper finite box",
            b.to_array()
        )));
    }
    let side = (grid * patch) as f64;
    if b.x2 <= 0.0 || b.y2 <= 0.0 || b.x1 >= side || b.y1 >= side {
        return Err(Error::input(format!(
            "grounding box {:?} lies outside the {side}×{side} model input",
            b.to_array()
        )));
    }
    let p = patch as f64;
    let mut mask = vec![false; grid * grid];
    for r in 0..grid {
        let cy = (r as f64 + 0.5) * p;
        for c in 0..grid {
            let cx = (c as f64 + 0.5) * p;
            mask[r * grid + c] = cx >= b.x1 && cx <= b.x2 && cy >= b.y1 && cy <= b.y2;
        }
    }
    if !mask.iter().any(|&m| m) {
        let cell = |v: f64| ((v / p).floor().max(0.0) as usize).min(grid - 1);
        let (cx, cy) = ((b.x1 + b.x2) / 2.0, (b.y1 + b.y2) / 2.0);
        mask[cell(cy) * grid + cell(cx)] = true;
    }
    Ok(mask)
}

/// Rows `rows` of `M_roll = M̃_L ⋯ M̃_1`, averaged: `[B, N]` (differentiable).
///
/// `probs[l]` is layer `l + 1`'s head-mean attention `[B, N, N]` over the whole sequence (the
/// joint forward's `probs`). As [`crate::policy::rollout::rollout_rows`], the product runs from
/// the rows down: `e_rᵀ M̃_L`, then `· M̃_{L−1}`, …, at `|rows|·N²` per layer.
pub fn rollout_mean_rows(probs: &[Tensor], rows: Range<usize>) -> Result<Tensor> {
    let first = probs
        .first()
        .ok_or_else(|| Error::input("rollout: no attention layers"))?;
    let (b, n, n2) = first.dims3()?;
    if n != n2 || rows.is_empty() || rows.end > n {
        return Err(Error::input(format!(
            "rollout: rows {rows:?} of attention {:?} (square [B, N, N] expected)",
            first.dims()
        )));
    }
    let (dtype, device) = (first.dtype(), first.device());
    let eye = Tensor::eye(n, dtype, device)?;
    let h = rows.len();
    let mut onehot = vec![0f32; h * n];
    for (i, r) in rows.enumerate() {
        onehot[i * n + r] = 1.0;
    }
    let mut cur = Tensor::from_vec(onehot, (1, h, n), device)?
        .to_dtype(dtype)?
        .broadcast_as((b, h, n))?
        .contiguous()?;
    for (l, m) in probs.iter().enumerate().rev() {
        if m.dims() != [b, n, n] {
            return Err(Error::input(format!(
                "rollout: layer {l} attention is {:?}, layer 0's [{b}, {n}, {n}]",
                m.dims()
            )));
        }
        let a = m.broadcast_add(&eye)?;
        let a = a.broadcast_div(&a.sum_keepdim(2)?)?;
        cur = cur.matmul(&a)?;
    }
    Ok(cur.mean(1)?)
}

/// Eq. ag-loss per row from `A` (`[B, N]`, e.g. [`rollout_mean_rows`]) and 0/1 column weights
/// `omega` (Ω's columns) and `base` (every base-patch column of the target view): `[B]`.
pub fn ag_loss(a: &Tensor, omega: &Tensor, base: &Tensor, eps: f64) -> Result<Tensor> {
    let num = ((a * omega)?.sum(1)? + eps)?;
    let den = ((a * base)?.sum(1)? + eps)?;
    Ok((den.log()? - num.log()?)?)
}

/// The batch's `L_ag`: the mean of eq. ag-loss over the rows with a target (`None` if no row
/// has one). `patch_columns(camera)` gives a view's base-patch token range in the sequence.
pub fn grounding_loss(
    probs: &[Tensor],
    action_rows: Range<usize>,
    targets: &[Option<RegionTarget>],
    patch_columns: impl Fn(usize) -> Option<Range<usize>>,
    eps: f64,
) -> Result<Option<Tensor>> {
    let masks = targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            t.as_ref()
                .map(|t| {
                    let cols = patch_columns(t.camera).ok_or_else(|| {
                        Error::input(format!(
                            "grounding target of row {i}: camera {} is not in the prefix",
                            t.camera
                        ))
                    })?;
                    Ok((cols, t.inside.as_slice()))
                })
                .transpose()
        })
        .collect::<Result<Vec<_>>>()?;
    grounding_loss_over(probs, action_rows, &masks, eps)
}

/// The crop-grounding term `L_ag^c`: eq. ag-loss over the crop segment's patch columns
/// `crop_columns` instead of the base view's, with `Ω` the crop patches of the decisive detail
/// (`omega[b]`, `None` for a row without one). Not in the paper, whose `L_ag` grounds the base
/// view only; see [`crate::objective::Objectives::lambda_ag_crop`].
pub fn crop_grounding_loss(
    probs: &[Tensor],
    action_rows: Range<usize>,
    omega: &[Option<Vec<bool>>],
    crop_columns: Range<usize>,
    eps: f64,
) -> Result<Option<Tensor>> {
    let masks: Vec<_> = omega
        .iter()
        .map(|m| m.as_ref().map(|m| (crop_columns.clone(), m.as_slice())))
        .collect();
    grounding_loss_over(probs, action_rows, &masks, eps)
}

/// Eq. ag-loss averaged over the rows with a mask: `masks[b]` is that row's token columns (the
/// denominator's) and, per column, whether it is in `Ω`.
fn grounding_loss_over(
    probs: &[Tensor],
    action_rows: Range<usize>,
    masks: &[Option<(Range<usize>, &[bool])>],
    eps: f64,
) -> Result<Option<Tensor>> {
    let first = probs
        .first()
        .ok_or_else(|| Error::input("grounding loss: no attention layers"))?;
    let (b, n, _) = first.dims3()?;
    if masks.len() != b {
        return Err(Error::input(format!(
            "grounding loss: {} targets for {b} rows",
            masks.len()
        )));
    }
    let rows: Vec<u32> = (0..b as u32)
        .filter(|&i| masks[i as usize].is_some())
        .collect();
    if rows.is_empty() {
        return Ok(None);
    }
    let (mut omega, mut base) = (vec![0f32; rows.len() * n], vec![0f32; rows.len() * n]);
    for (k, &i) in rows.iter().enumerate() {
        let Some((cols, inside)) = &masks[i as usize] else {
            continue;
        };
        if cols.len() != inside.len() || cols.end > n {
            return Err(Error::input(format!(
                "grounding target of row {i}: {} patch flags for {} patches",
                inside.len(),
                cols.len()
            )));
        }
        for (j, c) in cols.clone().enumerate() {
            base[k * n + c] = 1.0;
            omega[k * n + c] = f32::from(u8::from(inside[j]));
        }
    }
    let device: &Device = first.device();
    let dtype: DType = first.dtype();
    let sel = Tensor::from_vec(rows.clone(), (rows.len(),), device)?;
    let probs: Vec<Tensor> = probs
        .iter()
        .map(|p| p.index_select(&sel, 0))
        .collect::<candle_core::Result<_>>()?;
    let a = rollout_mean_rows(&probs, action_rows)?;
    let omega = Tensor::from_vec(omega, (rows.len(), n), device)?.to_dtype(dtype)?;
    let base = Tensor::from_vec(base, (rows.len(), n), device)?.to_dtype(dtype)?;
    Ok(Some(ag_loss(&a, &omega, &base, eps)?.mean_all()?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gradcheck;
    use crate::nn::norm::softmax_last;
    use crate::policy::rollout::{layer_matrix, rollout_rows, TokenLayout};
    use rand::{Rng, SeedableRng};

    /// Row-stochastic `[B, N, N]` attention with an optional key mask (masked keys get 0).
    fn random_probs(rng: &mut impl Rng, b: usize, n: usize, valid: &[bool]) -> Vec<f64> {
        let mut out = Vec::with_capacity(b * n * n);
        for _ in 0..b {
            for q in 0..n {
                let raw: Vec<f64> = (0..n)
                    .map(|k| {
                        if valid[k] && valid[q] {
                            rng.random::<f64>().powi(3)
                        } else if valid[q] {
                            0.0
                        } else {
                            1.0 // a fully masked row softmaxes to uniform
                        }
                    })
                    .collect();
                let s: f64 = raw.iter().sum();
                out.extend(raw.iter().map(|v| v / s));
            }
        }
        out
    }

    #[test]
    fn rollout_rows_equal_the_inference_rollout_with_padding_dropped() -> Result<()> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let (b, n, layers) = (2, 12, 4);
        // Token 5 is padding: inference drops it, the training rollout keeps it.
        let valid: Vec<bool> = (0..n).map(|i| i != 5).collect();
        let per_layer: Vec<Vec<f64>> = (0..layers)
            .map(|_| random_probs(&mut rng, b, n, &valid))
            .collect();
        let rows = 8..11;
        let probs: Vec<Tensor> = per_layer
            .iter()
            .map(|v| Tensor::from_vec(v.clone(), (b, n, n), &Device::Cpu))
            .collect::<candle_core::Result<_>>()?;
        let got = rollout_mean_rows(&probs, rows.clone())?.to_vec2::<f64>()?;
        for (bi, got_row) in got.iter().enumerate() {
            // The inference side: one "prefix pass" over all N tokens (suffix empty).
            let layout = TokenLayout::new(1, n, 0);
            let mats: Vec<_> = per_layer
                .iter()
                .map(|v| {
                    let m: Vec<f32> = v[bi * n * n..(bi + 1) * n * n]
                        .iter()
                        .map(|&x| x as f32)
                        .collect();
                    layer_matrix(&layout, &m, &[], &valid)
                })
                .collect::<std::result::Result<_, _>>()
                .map_err(|e| Error::internal(e.to_string()))?;
            let want = rollout_rows(&mats, &rows.clone().collect::<Vec<_>>())
                .map_err(|e| Error::internal(e.to_string()))?;
            for (k, g) in got_row.iter().enumerate() {
                let w: f64 =
                    rows.clone().map(|r| want.row(r).unwrap()[k]).sum::<f64>() / rows.len() as f64;
                // Inference reads f32 probabilities; the reference here is f64.
                assert!((g - w).abs() < 1e-6, "row {bi} col {k}: {g} vs {w}");
            }
            assert_eq!(got_row[5], 0.0, "no mass reaches the padded token");
        }
        Ok(())
    }

    #[test]
    fn ag_loss_is_near_zero_inside_and_large_outside() -> Result<()> {
        let d = Device::Cpu;
        // Six columns: 0..4 base patches, Ω = {1, 2}; column 5 is text.
        let omega = Tensor::new(&[[0f64, 1.0, 1.0, 0.0, 0.0, 0.0]], &d)?;
        let base = Tensor::new(&[[1f64, 1.0, 1.0, 1.0, 0.0, 0.0]], &d)?;
        let inside = Tensor::new(&[[0f64, 0.3, 0.2, 0.0, 0.0, 0.5]], &d)?;
        let outside = Tensor::new(&[[0.25f64, 0.0, 0.0, 0.25, 0.0, 0.5]], &d)?;
        let li = ag_loss(&inside, &omega, &base, AG_EPS)?.to_vec1::<f64>()?[0];
        let lo = ag_loss(&outside, &omega, &base, AG_EPS)?.to_vec1::<f64>()?[0];
        assert!(li.abs() < 1e-12, "{li}");
        // −log(ε / (0.5 + ε)) ≈ 13.1.
        assert!((lo - ((0.5 + AG_EPS) / AG_EPS).ln()).abs() < 1e-9, "{lo}");
        Ok(())
    }

    /// `L_ag` from attention logits through softmax, rollout and eq. ag-loss, against central
    /// differences in f64, and against a direct float64 evaluation of the formula.
    #[test]
    fn grounding_loss_matches_float64_reference_and_finite_differences() -> Result<()> {
        let (b, n, layers, grid) = (2, 7, 3, 2);
        let logits: Vec<candle_core::Var> = (0..layers)
            .map(|l| gradcheck::var(&[b, n, n], 40 + l as u64))
            .collect::<candle_core::Result<_>>()?;
        let targets = vec![
            Some(RegionTarget {
                camera: 0,
                inside: vec![true, false, false, true],
                box_normalized: [0.0, 0.0, 1.0, 1.0],
            }),
            Some(RegionTarget {
                camera: 0,
                inside: vec![false, true, false, false],
                box_normalized: [0.0, 0.0, 1.0, 1.0],
            }),
        ];
        let rows = 5..7;
        let f = || -> candle_core::Result<Tensor> {
            let probs: Vec<Tensor> = logits
                .iter()
                .map(|v| softmax_last(&(v.as_tensor() * 3.0)?))
                .collect::<candle_core::Result<_>>()?;
            grounding_loss(&probs, rows.clone(), &targets, |_| Some(1..5), AG_EPS)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?
                .ok_or_else(|| candle_core::Error::Msg("no loss".into()))
        };
        let worst = gradcheck::check(&logits, f, 40)?;
        assert!(
            worst < 1e-6,
            "finite differences: worst relative error {worst}"
        );

        // Float64 reference: dense matrices, plain loops.
        let mats: Vec<Vec<Vec<Vec<f64>>>> = logits
            .iter()
            .map(|v| {
                let x = v.as_tensor().to_vec3::<f64>().unwrap();
                x.iter()
                    .map(|m| {
                        m.iter()
                            .enumerate()
                            .map(|(i, row)| {
                                let mx = row.iter().cloned().fold(f64::MIN, f64::max);
                                let e: Vec<f64> =
                                    row.iter().map(|z| (3.0 * (z - mx)).exp()).collect();
                                let s: f64 = e.iter().sum();
                                let mut r: Vec<f64> = e.iter().map(|z| z / s).collect();
                                r[i] += 1.0;
                                let s2: f64 = r.iter().sum();
                                r.iter().map(|z| z / s2).collect()
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let mut want = 0.0;
        for (bi, t) in targets.iter().enumerate() {
            let t = t.as_ref().unwrap();
            let mut a = vec![0f64; n];
            for r in rows.clone() {
                let mut cur = vec![0f64; n];
                cur[r] = 1.0;
                for m in mats.iter().rev() {
                    let mut next = vec![0f64; n];
                    for i in 0..n {
                        for j in 0..n {
                            next[j] += cur[i] * m[bi][i][j];
                        }
                    }
                    cur = next;
                }
                for j in 0..n {
                    a[j] += cur[j] / rows.len() as f64;
                }
            }
            let num: f64 = (0..grid * grid)
                .filter(|&p| t.inside[p])
                .map(|p| a[1 + p])
                .sum();
            let den: f64 = (0..grid * grid).map(|p| a[1 + p]).sum();
            want += -((num + AG_EPS) / (den + AG_EPS)).ln() / b as f64;
        }
        let got = f()?.to_scalar::<f64>()?;
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        Ok(())
    }

    #[test]
    fn omega_holds_the_patch_centres_inside_the_box() -> Result<()> {
        // 16×16 grid of 14 px: centres at 7, 21, 35, …
        let m = patch_mask(&PixelBox::new(14.0, 0.0, 42.0, 20.0), 16, 14)?;
        let on: Vec<usize> = (0..256).filter(|&i| m[i]).collect();
        assert_eq!(on, vec![1, 2]);
        // A 4-pixel box between centres: the patch under its centre.
        let m = patch_mask(&PixelBox::new(100.0, 30.0, 104.0, 33.0), 16, 14)?;
        let on: Vec<usize> = (0..256).filter(|&i| m[i]).collect();
        assert_eq!(on, vec![2 * 16 + 7]);
        assert!(patch_mask(&PixelBox::new(230.0, 0.0, 240.0, 9.0), 16, 14).is_err());
        assert!(patch_mask(&PixelBox::new(5.0, 5.0, 5.0, 9.0), 16, 14).is_err());
        Ok(())
    }

    #[test]
    fn rows_without_a_target_do_not_count() -> Result<()> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let n = 6;
        let valid = vec![true; n];
        let p: Vec<Tensor> = (0..2)
            .map(|_| {
                Tensor::from_vec(
                    random_probs(&mut rng, 2, n, &valid),
                    (2, n, n),
                    &Device::Cpu,
                )
            })
            .collect::<candle_core::Result<_>>()?;
        let t = RegionTarget {
            camera: 0,
            inside: vec![true, false, false, false],
            box_normalized: [0.0, 0.0, 1.0, 1.0],
        };
        let both = grounding_loss(&p, 4..6, &[None, Some(t.clone())], |_| Some(0..4), AG_EPS)?
            .unwrap()
            .to_scalar::<f64>()?;
        let row1: Vec<Tensor> = p.iter().map(|x| x.narrow(0, 1, 1).unwrap()).collect();
        let alone = grounding_loss(&row1, 4..6, &[Some(t)], |_| Some(0..4), AG_EPS)?
            .unwrap()
            .to_scalar::<f64>()?;
        assert!((both - alone).abs() < 1e-14);
        assert!(grounding_loss(&p, 4..6, &[None, None], |_| Some(0..4), AG_EPS)?.is_none());
        Ok(())
    }

    /// The crop term is eq. ag-loss over the crop's columns: the same value as the base term
    /// pointed at those columns, over the rows that have a detail only.
    #[test]
    fn the_crop_term_is_eq_ag_loss_over_the_crop_columns() -> Result<()> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let (b, n) = (3, 10);
        let valid = vec![true; n];
        let probs: Vec<Tensor> = (0..2)
            .map(|_| {
                Tensor::from_vec(
                    random_probs(&mut rng, b, n, &valid),
                    (b, n, n),
                    &Device::Cpu,
                )
            })
            .collect::<candle_core::Result<_>>()?;
        let crop = 4..8;
        let omega = vec![
            Some(vec![false, true, true, false]),
            None,
            Some(vec![true, false, false, false]),
        ];
        let got = crop_grounding_loss(&probs, 8..10, &omega, crop.clone(), AG_EPS)?
            .ok_or_else(|| Error::internal("no loss"))?
            .to_scalar::<f64>()?;
        // The rows with a detail, as base targets whose "view" is the crop segment.
        let keep: Vec<Tensor> = probs
            .iter()
            .map(|p| p.index_select(&Tensor::new(&[0u32, 2], &Device::Cpu)?, 0))
            .collect::<candle_core::Result<_>>()?;
        let targets: Vec<Option<RegionTarget>> = [0, 2]
            .iter()
            .map(|&i| {
                omega[i].clone().map(|inside| RegionTarget {
                    camera: 0,
                    inside,
                    box_normalized: [0.0, 0.0, 1.0, 1.0],
                })
            })
            .collect();
        let want = grounding_loss(&keep, 8..10, &targets, |_| Some(crop.clone()), AG_EPS)?
            .ok_or_else(|| Error::internal("no loss"))?
            .to_scalar::<f64>()?;
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        assert!(got > 0.0);
        let none = crop_grounding_loss(&probs, 8..10, &[None, None, None], crop, AG_EPS)?;
        assert!(none.is_none());
        Ok(())
    }
}
