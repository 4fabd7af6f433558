//! Action-conditioned attention rollout (paper §"Attention-Guided Local Refinement" and Appendix
//! "Rollout Aggregation", eqs. `eq:rollout-layer-app` and `eq:rollout-app`; Abnar & Zuidema's
//! `compute_joint_attention`).
//!
//! # Square per-layer matrices from a KV-cached pi0
//!
//! pi0 runs the prefix (images, text) once and then, at every Euler step, only the suffix tokens
//! (state + actions) against the cached prefix keys. A step therefore yields a *rectangular* block
//! `[heads, Sx, P + Sx]` (suffix queries × prefix∪suffix keys) and the prefix pass yields
//! `[heads, P, P]` (the prefix never attends to the suffix). A product of rectangular blocks is not
//! a rollout, so for every layer we assemble the square matrix over all `N = P + Sx` tokens:
//!
//! ```text
//!            keys: prefix (P)        suffix (Sx)
//! rows 0..P   [ prefix pass, head-mean |     0        ]
//! rows P..N   [ head- and step-mean of the sampled suffix rows ]
//! ```
//!
//! and then apply `M̃_l = RowNorm(I + M_l)`, `M_roll = M̃_L ⋯ M̃_1`. The prefix rows do not depend
//! on the denoising step, so averaging them over `Q` is the same as taking the prefix pass once.
//!
//! # Invalid tokens
//!
//! Padding tokens and the tokens of masked cameras are *dropped* before `I + M` is formed: the
//! matrix is built over the valid tokens only (in their original order). Their rows are degenerate
//! (a fully masked query softmaxes to uniform garbage), and by the attention mask no valid query
//! attends to them, so their columns carry zero mass; keeping them would add identity rows that
//! are pure noise and, with `I`, give them self-mass that a real model never routes. Dropping them
//! makes the result identical to a sequence that never contained them (tested). Any residual mass
//! that a valid row puts on a dropped column (there is none for a finite `big_neg` mask in f32) is
//! discarded by the row normalisation. Results are reported in the full `N`-token frame, with
//! zeros in dropped columns.
//!
//! # Denoising steps `Q`
//!
//! The paper numbers Euler steps from 1: `Q = {3, 6, 9}` of a 10-step solver. We keep that
//! 1-based convention in [`RolloutConfig::steps`]; the zero-based loop indices are therefore
//! `{2, 5, 8}` (flow times `t = 0.8, 0.5, 0.2` in pi0's `t = 1 → 0` convention). Use
//! [`RolloutConfig::captures`] inside the Euler loop.

use std::ops::Range;

use thiserror::Error;

use crate::policy::invalid::{AttentionPass, InvalidRollout};

/// Which denoising steps contribute attention to the rollout (eq. `eq:rollout-layer-app`'s `Q`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RolloutConfig {
    /// 1-based Euler step numbers (the paper's numbering); default `{3, 6, 9}`.
    pub steps: Vec<usize>,
    /// Number of Euler steps of the solver (pi0: 10).
    pub num_steps: usize,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            steps: vec![3, 6, 9],
            num_steps: 10,
        }
    }
}

impl RolloutConfig {
    /// Zero-based loop indices of the captured steps, sorted; `{2, 5, 8}` for the default.
    pub fn step_indices(&self) -> Result<Vec<usize>, RolloutError> {
        if self.steps.is_empty() {
            return Err(RolloutError::BadSteps("no denoising step selected".into()));
        }
        let mut idx = Vec::with_capacity(self.steps.len());
        for &s in &self.steps {
            if s == 0 || s > self.num_steps {
                return Err(RolloutError::BadSteps(format!(
                    "step {s} is not in 1..={} (steps are 1-based)",
                    self.num_steps
                )));
            }
            if idx.contains(&(s - 1)) {
                return Err(RolloutError::BadSteps(format!("step {s} listed twice")));
            }
            idx.push(s - 1);
        }
        idx.sort_unstable();
        Ok(idx)
    }

    /// Whether the zero-based Euler loop index `step_index` (0 = first step, at `t = 1`) is in `Q`.
    pub fn captures(&self, step_index: usize) -> bool {
        self.steps.contains(&(step_index + 1))
    }
}

/// Shapes of one layer's attention probabilities.
///
/// The head counts of the two buffers are separate so that a caller may pre-average over heads
/// on the device and pass `1`: storing full `[8, P, P]` prefix probabilities for 18 layers costs
/// `18·8·P²·4 B ≈ 400 MB` at `P ≈ 830`, the head means only 1/8 of that. The mean over heads of
/// eq. `eq:rollout-layer-app` is the same either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenLayout {
    /// Heads in `prefix_probs` (pi0: 8; 1 if already head-averaged).
    pub prefix_heads: usize,
    /// Heads in each suffix step buffer (pi0: 8; 1 if already head-averaged).
    pub suffix_heads: usize,
    /// Prefix length `P` (pi0: 3·256 + 48 = 816; AtVLA adds the register tokens).
    pub prefix_len: usize,
    /// Suffix length `Sx` (pi0: 1 state + 50 action tokens).
    pub suffix_len: usize,
}

impl TokenLayout {
    /// A layout with the same head count in both buffers.
    pub fn new(heads: usize, prefix_len: usize, suffix_len: usize) -> Self {
        Self {
            prefix_heads: heads,
            suffix_heads: heads,
            prefix_len,
            suffix_len,
        }
    }

    /// Total number of tokens `N = P + Sx`.
    pub fn total(&self) -> usize {
        self.prefix_len + self.suffix_len
    }
}

/// Why a rollout could not be computed: an invalid rollout by the paper's rules (the policy falls
/// back to the base path) or a caller error.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RolloutError {
    /// An attention probability that enters the matrix is NaN/inf or negative.
    #[error("invalid rollout: {0}")]
    Invalid(#[from] InvalidRollout),
    /// The step set `Q` is empty, out of range or has duplicates.
    #[error("bad rollout step selection: {0}")]
    BadSteps(String),
    /// A buffer does not have the length its shape implies.
    #[error("{what}: expected {expected} values, got {got}")]
    ShapeMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// No captured denoising step was supplied for the suffix rows.
    #[error("no suffix attention step supplied")]
    NoSteps,
    /// A layout dimension is zero.
    #[error("empty layout: prefix heads = {prefix_heads}, suffix heads = {suffix_heads}, tokens = {tokens}")]
    EmptyLayout {
        prefix_heads: usize,
        suffix_heads: usize,
        tokens: usize,
    },
    /// No layer matrices were given.
    #[error("no layers")]
    NoLayers,
    /// Layer matrices disagree on the token set.
    #[error("layer {0} has a different token set than layer 0")]
    LayerMismatch(usize),
    /// A requested row or column index is out of range or refers to a dropped (invalid) token.
    #[error("token {index} is out of range (N = {n}) or invalid")]
    BadToken { index: usize, n: usize },
    /// A requested action row was not computed by [`rollout_rows`].
    #[error("row {0} was not computed by rollout_rows")]
    RowNotComputed(usize),
    /// Saliency needs at least one action row and one view.
    #[error("saliency needs at least one action row and one view")]
    EmptySelection,
    /// A view's patch range does not hold `grid²` tokens.
    #[error("view {view}: patch range has {len} tokens, grid {grid}x{grid} needs {expected}")]
    BadPatchRange {
        view: usize,
        len: usize,
        grid: usize,
        expected: usize,
    },
}

/// One layer's row-normalised square matrix `M̃_l` (eq. `eq:rollout-layer-app`) over the valid
/// tokens, row-major, `f64`.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerMatrix {
    n_full: usize,
    kept: Vec<usize>,
    data: Vec<f64>,
}

impl LayerMatrix {
    /// Number of tokens `N` of the full (undropped) sequence.
    pub fn full_len(&self) -> usize {
        self.n_full
    }

    /// Full-sequence indices of the kept (valid) tokens, ascending; row/column `i` of the matrix
    /// is token `kept()[i]`.
    pub fn kept(&self) -> &[usize] {
        &self.kept
    }

    /// Side of the square matrix (number of valid tokens).
    pub fn size(&self) -> usize {
        self.kept.len()
    }

    /// Row `i` (compact index) of `M̃_l`.
    pub fn row(&self, i: usize) -> &[f64] {
        let n = self.kept.len();
        &self.data[i * n..(i + 1) * n]
    }

    /// Entry for full-sequence tokens `(q, k)`; zero when either was dropped.
    pub fn get(&self, q: usize, k: usize) -> f64 {
        match (self.kept.binary_search(&q), self.kept.binary_search(&k)) {
            (Ok(i), Ok(j)) => self.data[i * self.kept.len() + j],
            _ => 0.0,
        }
    }
}

/// Adds `row[k]` for every kept column `k` into `out` (`cols` = kept columns, ascending; `dense`
/// when they are exactly `0..out.len()`, the common no-padding case, which then vectorises).
/// Returns false if any read value is NaN/inf or negative.
fn accumulate(out: &mut [f64], row: &[f32], cols: &[usize], dense: bool) -> bool {
    let mut ok = true;
    if dense {
        for (o, &v) in out.iter_mut().zip(row) {
            ok &= v.is_finite() & (v >= 0.0);
            *o += f64::from(v);
        }
    } else {
        for (o, &k) in out.iter_mut().zip(cols) {
            let v = row[k];
            ok &= v.is_finite() & (v >= 0.0);
            *o += f64::from(v);
        }
    }
    ok
}

/// Locates the first bad probability of a row and names the rule it breaks.
fn bad_probability(
    row: &[f32],
    cols: &[usize],
    pass: AttentionPass,
    head: usize,
    q: usize,
) -> InvalidRollout {
    let col = cols
        .iter()
        .copied()
        .find(|&k| !(row[k].is_finite() && row[k] >= 0.0))
        .unwrap_or(0);
    let value = row.get(col).copied().unwrap_or(f32::NAN);
    if value.is_finite() {
        InvalidRollout::NegativeAttention {
            pass,
            head,
            row: q,
            col,
            value,
        }
    } else {
        InvalidRollout::NonFiniteAttention {
            pass,
            head,
            row: q,
            col,
            value,
        }
    }
}

/// Builds `M̃_l = RowNorm(I + 1/(|H||Q|) Σ_m Σ_q M_{l,m,q})` (eq. `eq:rollout-layer-app`) for one
/// layer as a square matrix over the valid tokens.
///
/// * `prefix_probs`: `[prefix_heads, P, P]` softmax probabilities of the single prefix pass;
/// * `suffix_steps`: one `[suffix_heads, Sx, P + Sx]` buffer per captured denoising step in `Q`
///   (keys ordered `[prefix, suffix]`, as in the KV-cached step);
/// * `valid`: `[N]`, false for padding and masked-camera tokens, which are dropped (see the module
///   docs).
///
/// Only entries in valid rows and columns are read; they must be finite and non-negative.
pub fn layer_matrix(
    layout: &TokenLayout,
    prefix_probs: &[f32],
    suffix_steps: &[&[f32]],
    valid: &[bool],
) -> Result<LayerMatrix, RolloutError> {
    let (ph, sh) = (layout.prefix_heads, layout.suffix_heads);
    let (p, sx) = (layout.prefix_len, layout.suffix_len);
    let n_full = layout.total();
    if (p > 0 && ph == 0) || (sx > 0 && sh == 0) || n_full == 0 {
        return Err(RolloutError::EmptyLayout {
            prefix_heads: ph,
            suffix_heads: sh,
            tokens: n_full,
        });
    }
    if valid.len() != n_full {
        return Err(RolloutError::ShapeMismatch {
            what: "valid mask",
            expected: n_full,
            got: valid.len(),
        });
    }
    if prefix_probs.len() != ph * p * p {
        return Err(RolloutError::ShapeMismatch {
            what: "prefix attention [heads, P, P]",
            expected: ph * p * p,
            got: prefix_probs.len(),
        });
    }
    if sx > 0 && suffix_steps.is_empty() {
        return Err(RolloutError::NoSteps);
    }
    for st in suffix_steps {
        if st.len() != sh * sx * n_full {
            return Err(RolloutError::ShapeMismatch {
                what: "suffix attention [heads, Sx, P+Sx]",
                expected: sh * sx * n_full,
                got: st.len(),
            });
        }
    }

    let kept: Vec<usize> = (0..n_full).filter(|&i| valid[i]).collect();
    let n = kept.len();
    let kept_prefix = kept.partition_point(|&i| i < p);
    let (prefix_cols, dense_prefix) = (&kept[..kept_prefix], kept_prefix == p);
    let dense_all = n == n_full;
    let mut data = vec![0.0f64; n * n];

    for (ci, &q) in kept.iter().enumerate() {
        let out = &mut data[ci * n..(ci + 1) * n];
        if q < p {
            // Prefix row: prefix pass only; the suffix columns stay zero (prefix never sees the
            // suffix).
            for h in 0..ph {
                let row = &prefix_probs[(h * p + q) * p..(h * p + q + 1) * p];
                if !accumulate(&mut out[..kept_prefix], row, prefix_cols, dense_prefix) {
                    return Err(
                        bad_probability(row, prefix_cols, AttentionPass::Prefix, h, q).into(),
                    );
                }
            }
            let inv = 1.0 / ph as f64;
            out.iter_mut().for_each(|v| *v *= inv);
        } else {
            let s = q - p;
            for st in suffix_steps {
                for h in 0..sh {
                    let row = &st[(h * sx + s) * n_full..(h * sx + s + 1) * n_full];
                    if !accumulate(out, row, &kept, dense_all) {
                        return Err(bad_probability(row, &kept, AttentionPass::Suffix, h, q).into());
                    }
                }
            }
            let inv = 1.0 / (sh * suffix_steps.len()) as f64;
            out.iter_mut().for_each(|v| *v *= inv);
        }
        // Residual connection, then RowNorm. The +1 on the diagonal keeps every row sum ≥ 1, so
        // the division is always safe.
        out[ci] += 1.0;
        let inv_sum = 1.0 / out.iter().sum::<f64>();
        out.iter_mut().for_each(|v| *v *= inv_sum);
    }
    Ok(LayerMatrix { n_full, kept, data })
}

/// Selected rows of the rollout `M_roll = M̃_L M̃_{L−1} ⋯ M̃_1` (eq. `eq:rollout-app`), in the
/// full token frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutRows {
    /// Full-sequence token index of each computed row.
    pub rows: Vec<usize>,
    /// Number of tokens `N` (row length).
    pub n: usize,
    /// `rows.len() × N`, row-major; dropped tokens' columns are zero.
    pub values: Vec<f64>,
}

impl RolloutRows {
    /// The rollout row of full-sequence token `token`, if it was computed.
    pub fn row(&self, token: usize) -> Option<&[f64]> {
        self.rows
            .iter()
            .position(|&r| r == token)
            .map(|i| &self.values[i * self.n..(i + 1) * self.n])
    }
}

/// Rows `rows` (full-sequence token indices) of `M_roll = M̃_L ⋯ M̃_1` (eq. `eq:rollout-app`,
/// Abnar & Zuidema: later layers multiply on the left), with `layers[0] = M̃_1` (first layer).
///
/// Only the requested rows are formed: starting from unit row vectors `e_r`, we multiply by `M̃_L`,
/// then `M̃_{L−1}`, …, `M̃_1`, i.e. `e_rᵀ M̃_L ⋯ M̃_1`, at a cost of `rows × n × n` per layer
/// instead of `n³`.
pub fn rollout_rows(layers: &[LayerMatrix], rows: &[usize]) -> Result<RolloutRows, RolloutError> {
    let first = layers.first().ok_or(RolloutError::NoLayers)?;
    for (i, l) in layers.iter().enumerate().skip(1) {
        if l.n_full != first.n_full || l.kept != first.kept {
            return Err(RolloutError::LayerMismatch(i));
        }
    }
    let n = first.size();
    let mut compact_rows = Vec::with_capacity(rows.len());
    for &r in rows {
        match first.kept.binary_search(&r) {
            Ok(i) => compact_rows.push(i),
            Err(_) => {
                return Err(RolloutError::BadToken {
                    index: r,
                    n: first.n_full,
                })
            }
        }
    }

    // All requested rows advance together as one `rows × n` block, so each row of M̃ is read
    // once per layer for every requested row (cache-friendly; same rows·n² flops).
    let nr = compact_rows.len();
    if nr == 0 {
        // Nothing requested (also covers n = 0: every row index would have been rejected).
        return Ok(RolloutRows {
            rows: Vec::new(),
            n: first.n_full,
            values: Vec::new(),
        });
    }
    let mut cur = vec![0.0f64; nr * n];
    for (ri, &cr) in compact_rows.iter().enumerate() {
        cur[ri * n + cr] = 1.0;
    }
    let mut next = vec![0.0f64; nr * n];
    for layer in layers.iter().rev() {
        // next = cur · M̃: accumulate rows of M̃ weighted by the entries of cur.
        next.iter_mut().for_each(|v| *v = 0.0);
        for i in 0..n {
            let m = layer.row(i);
            for (c, o) in cur.chunks_exact(n).zip(next.chunks_exact_mut(n)) {
                let w = c[i];
                if w != 0.0 {
                    for (o, &mv) in o.iter_mut().zip(m) {
                        *o += w * mv;
                    }
                }
            }
        }
        std::mem::swap(&mut cur, &mut next);
    }
    let mut values = vec![0.0f64; nr * first.n_full];
    for (c, out) in cur
        .chunks_exact(n)
        .zip(values.chunks_exact_mut(first.n_full))
    {
        for (&k, &v) in first.kept.iter().zip(c) {
            out[k] = v;
        }
    }
    Ok(RolloutRows {
        rows: rows.to_vec(),
        n: first.n_full,
        values,
    })
}

/// A `grid × grid` saliency map `S_t` of one view, row-major (patch `(r, c)` at `r * grid + c`,
/// SigLIP's raster order).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SaliencyMap {
    /// Grid side `g` (16 for SigLIP-224/14).
    pub grid: usize,
    /// `g²` values.
    pub values: Vec<f32>,
}

/// Saliency maps (§"Attention-Guided Local Refinement": "average the entries from the first `h`
/// action-token rows to the base image-token columns and reshape them into a 16×16 map").
///
/// For view `v`, `S_v[p] = 1/|rows| Σ_{r ∈ action_rows} M_roll[r, patch_columns[v].start + p]`.
/// Only each view's `grid²` base-image patch columns are read; register, text, state, crop and
/// other views' columns are excluded by construction. `action_rows` (full-sequence indices, the
/// first `h` action tokens, see [`action_rows`]) must all have been computed by [`rollout_rows`].
pub fn saliency(
    rollout: &RolloutRows,
    action_rows: &[usize],
    patch_columns: &[Range<usize>],
    grid: usize,
) -> Result<Vec<SaliencyMap>, RolloutError> {
    if action_rows.is_empty() || patch_columns.is_empty() || grid == 0 {
        return Err(RolloutError::EmptySelection);
    }
    let rows: Vec<&[f64]> = action_rows
        .iter()
        .map(|&r| rollout.row(r).ok_or(RolloutError::RowNotComputed(r)))
        .collect::<Result<_, _>>()?;
    let inv = 1.0 / rows.len() as f64;
    patch_columns
        .iter()
        .enumerate()
        .map(|(view, cols)| {
            if cols.len() != grid * grid {
                return Err(RolloutError::BadPatchRange {
                    view,
                    len: cols.len(),
                    grid,
                    expected: grid * grid,
                });
            }
            if cols.end > rollout.n {
                return Err(RolloutError::BadToken {
                    index: cols.end - 1,
                    n: rollout.n,
                });
            }
            let values = cols
                .clone()
                .map(|c| (rows.iter().map(|r| r[c]).sum::<f64>() * inv) as f32)
                .collect();
            Ok(SaliencyMap { grid, values })
        })
        .collect()
}

/// Full-sequence indices of the first `h` action tokens: the suffix is `[state tokens, actions]`
/// (pi0: one state token, so actions start at `P + 1`; pi0.5: none).
pub fn action_rows(prefix_len: usize, state_tokens: usize, h: usize) -> Range<usize> {
    let start = prefix_len + state_tokens;
    start..start + h
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Patch-token column ranges of `views` consecutive `[registers, patches]` blocks at the start
    /// of the prefix (eq. `eq:base-prefix`).
    fn view_patch_columns(views: usize, registers: usize, patches: usize) -> Vec<Range<usize>> {
        (0..views)
            .map(|v| {
                let start = v * (registers + patches) + registers;
                start..start + patches
            })
            .collect()
    }

    /// A random pi0-like attention problem: prefix-LM masks, some invalid tokens whose rows are
    /// uniform garbage and whose columns are never attended.
    struct Problem {
        layout: TokenLayout,
        valid: Vec<bool>,
        /// per layer: prefix [heads, P, P]
        prefix: Vec<Vec<f32>>,
        /// per layer, per step: [heads, Sx, N]
        suffix: Vec<Vec<Vec<f32>>>,
    }

    fn softmax_row(rng: &mut impl Rng, allowed: &[bool], peaky: f32) -> Vec<f32> {
        let logits: Vec<f32> = allowed
            .iter()
            .map(|&a| {
                if a {
                    rng.random_range(-peaky..peaky)
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        let m = logits.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        if m == f32::NEG_INFINITY {
            // Fully masked query: uniform garbage, like a finite big_neg mask.
            return vec![1.0 / allowed.len() as f32; allowed.len()];
        }
        let e: Vec<f32> = logits.iter().map(|&l| (l - m).exp()).collect();
        let s: f32 = e.iter().sum();
        e.iter().map(|v| v / s).collect()
    }

    fn random_problem(
        rng: &mut impl Rng,
        layout: TokenLayout,
        layers: usize,
        steps: usize,
        valid: Vec<bool>,
    ) -> Problem {
        let (h, p, sx) = (layout.prefix_heads, layout.prefix_len, layout.suffix_len);
        let n = layout.total();
        let mut prefix = Vec::new();
        let mut suffix = Vec::new();
        for _ in 0..layers {
            let mut pre = Vec::with_capacity(h * p * p);
            for _ in 0..h {
                for q in 0..p {
                    let allowed: Vec<bool> = (0..p).map(|k| valid[q] && valid[k]).collect();
                    pre.extend(softmax_row(rng, &allowed, 3.0));
                }
            }
            prefix.push(pre);
            let mut per_step = Vec::new();
            for _ in 0..steps {
                let mut suf = Vec::with_capacity(h * sx * n);
                for _ in 0..h {
                    for s in 0..sx {
                        let q = p + s;
                        // state (s = 0) sees prefix + itself; actions see everything valid.
                        let allowed: Vec<bool> = (0..n)
                            .map(|k| valid[q] && valid[k] && (k < p || s > 0 || k == p))
                            .collect();
                        suf.extend(softmax_row(rng, &allowed, 3.0));
                    }
                }
                per_step.push(suf);
            }
            suffix.push(per_step);
        }
        Problem {
            layout,
            valid,
            prefix,
            suffix,
        }
    }

    fn build_layers(pb: &Problem) -> Vec<LayerMatrix> {
        pb.prefix
            .iter()
            .zip(&pb.suffix)
            .map(|(pre, steps)| {
                let refs: Vec<&[f32]> = steps.iter().map(|s| s.as_slice()).collect();
                layer_matrix(&pb.layout, pre, &refs, &pb.valid).unwrap()
            })
            .collect()
    }

    /// Independent straightforward oracle: dense `N_valid × N_valid` matrices, head/step mean,
    /// `(A + I)` row-normalised, `R_1 = Ã_1`, `R_l = Ã_l · R_{l−1}` (Abnar & Zuidema). Returns the
    /// full matrix in the compact (valid) frame plus the kept indices.
    // Plain index loops on purpose: the oracle should read like the formula.
    #[allow(clippy::needless_range_loop)]
    fn oracle(pb: &Problem) -> (Vec<usize>, Vec<Vec<f64>>) {
        let (h, p, sx) = (
            pb.layout.prefix_heads,
            pb.layout.prefix_len,
            pb.layout.suffix_len,
        );
        let n_full = pb.layout.total();
        let kept: Vec<usize> = (0..n_full).filter(|&i| pb.valid[i]).collect();
        let n = kept.len();
        let mut r: Option<Vec<Vec<f64>>> = None;
        for (pre, steps) in pb.prefix.iter().zip(&pb.suffix) {
            // Dense full-frame A (N_full × N_full).
            let mut a = vec![vec![0.0f64; n_full]; n_full];
            for (q, a_row) in a.iter_mut().enumerate().take(p) {
                for (k, v) in a_row.iter_mut().enumerate().take(p) {
                    let mut s = 0.0;
                    for hh in 0..h {
                        s += f64::from(pre[hh * p * p + q * p + k]);
                    }
                    *v = s / h as f64;
                }
            }
            for si in 0..sx {
                for k in 0..n_full {
                    let mut s = 0.0;
                    for st in steps {
                        for hh in 0..h {
                            s += f64::from(st[hh * sx * n_full + si * n_full + k]);
                        }
                    }
                    a[p + si][k] = s / (h * steps.len()) as f64;
                }
            }
            // Restrict to valid, add I, row-normalise.
            let mut t = vec![vec![0.0f64; n]; n];
            for i in 0..n {
                for j in 0..n {
                    t[i][j] = a[kept[i]][kept[j]] + if i == j { 1.0 } else { 0.0 };
                }
                let s: f64 = t[i].iter().sum();
                for j in 0..n {
                    t[i][j] /= s;
                }
            }
            r = Some(match r {
                None => t,
                Some(prev) => {
                    // t · prev
                    let mut out = vec![vec![0.0f64; n]; n];
                    for i in 0..n {
                        for k in 0..n {
                            let w = t[i][k];
                            for j in 0..n {
                                out[i][j] += w * prev[k][j];
                            }
                        }
                    }
                    out
                }
            });
        }
        (kept, r.unwrap())
    }

    fn mask_with_invalid(n: usize, invalid: &[usize]) -> Vec<bool> {
        (0..n).map(|i| !invalid.contains(&i)).collect()
    }

    #[test]
    fn step_config_is_one_based() {
        let c = RolloutConfig::default();
        assert_eq!(c.step_indices().unwrap(), vec![2, 5, 8]);
        let captured: Vec<usize> = (0..10).filter(|&i| c.captures(i)).collect();
        assert_eq!(captured, vec![2, 5, 8]);
        assert!(RolloutConfig {
            steps: vec![0],
            num_steps: 10
        }
        .step_indices()
        .is_err());
        assert!(RolloutConfig {
            steps: vec![11],
            num_steps: 10
        }
        .step_indices()
        .is_err());
        assert!(RolloutConfig {
            steps: vec![3, 3],
            num_steps: 10
        }
        .step_indices()
        .is_err());
        assert!(RolloutConfig {
            steps: vec![],
            num_steps: 10
        }
        .step_indices()
        .is_err());
        assert_eq!(
            RolloutConfig {
                steps: vec![9, 1],
                num_steps: 10
            }
            .step_indices()
            .unwrap(),
            vec![0, 8]
        );
    }

    #[test]
    fn matches_dense_abnar_oracle() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(42);
        for (heads, p, sx, layers, steps, invalid) in [
            (2usize, 12usize, 5usize, 4usize, 3usize, vec![]),
            (3, 20, 7, 6, 1, vec![3, 4, 19]),
            (1, 9, 4, 1, 2, vec![0, 10]),
            (4, 30, 6, 18, 3, vec![5, 6, 7, 8, 29, 35]),
        ] {
            let layout = TokenLayout::new(heads, p, sx);
            let valid = mask_with_invalid(p + sx, &invalid);
            let pb = random_problem(&mut rng, layout, layers, steps, valid);
            let ls = build_layers(&pb);
            let (kept, dense) = oracle(&pb);
            let rows: Vec<usize> = kept.clone();
            let rr = rollout_rows(&ls, &rows).unwrap();
            for (ci, &r) in kept.iter().enumerate() {
                let row = rr.row(r).unwrap();
                for (cj, &c) in kept.iter().enumerate() {
                    let d = (row[c] - dense[ci][cj]).abs();
                    assert!(
                        d <= 1e-10,
                        "row {r} col {c}: {} vs {}",
                        row[c],
                        dense[ci][cj]
                    );
                }
                for &bad in &invalid {
                    assert_eq!(row[bad], 0.0);
                }
                // A product of row-stochastic matrices is row-stochastic.
                let s: f64 = row.iter().sum();
                assert!((s - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn layer_rows_sum_to_one_and_structure() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let layout = TokenLayout::new(2, 10, 4);
        let pb = random_problem(&mut rng, layout, 2, 3, mask_with_invalid(14, &[2, 12]));
        for l in build_layers(&pb) {
            assert_eq!(l.size(), 12);
            assert_eq!(l.full_len(), 14);
            for i in 0..l.size() {
                let s: f64 = l.row(i).iter().sum();
                assert!((s - 1.0).abs() < 1e-12);
                assert!(l.row(i).iter().all(|&v| v >= 0.0));
            }
            // Prefix rows never see the suffix.
            for q in 0..10 {
                for k in 10..14 {
                    assert_eq!(l.get(q, k), 0.0);
                }
            }
            // Dropped tokens read as zero.
            assert_eq!(l.get(2, 2), 0.0);
            assert_eq!(l.get(0, 12), 0.0);
            // With rows of A summing to 1, RowNorm(I + A) = (I + A) / 2: diagonal ≥ 1/2.
            for i in 0..l.size() {
                assert!(l.row(i)[i] >= 0.5 - 1e-12);
            }
        }
    }

    #[test]
    fn step_average_is_mean_of_steps() {
        // Averaging over two steps equals averaging over the duplicated mean step.
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let layout = TokenLayout::new(2, 6, 3);
        let pb = random_problem(&mut rng, layout, 1, 2, vec![true; 9]);
        let a = &pb.suffix[0][0];
        let b = &pb.suffix[0][1];
        let m: Vec<f32> = a.iter().zip(b).map(|(x, y)| 0.5 * (x + y)).collect();
        let l2 = layer_matrix(&layout, &pb.prefix[0], &[a, b], &pb.valid).unwrap();
        let l1 = layer_matrix(&layout, &pb.prefix[0], &[&m], &pb.valid).unwrap();
        for i in 0..9 {
            for j in 0..9 {
                assert!((l1.get(i, j) - l2.get(i, j)).abs() < 1e-7);
            }
        }
    }

    #[test]
    fn pre_averaged_heads_give_the_same_matrix() {
        // Passing head means with 1 head equals passing all heads (module docs: memory saving).
        let mut rng = rand::rngs::StdRng::seed_from_u64(21);
        let layout = TokenLayout::new(4, 8, 3);
        let pb = random_problem(&mut rng, layout, 1, 2, mask_with_invalid(11, &[1]));
        let head_mean = |buf: &[f32], heads: usize| -> Vec<f32> {
            let per = buf.len() / heads;
            (0..per)
                .map(|i| (0..heads).map(|h| buf[h * per + i]).sum::<f32>() / heads as f32)
                .collect()
        };
        let pre1 = head_mean(&pb.prefix[0], 4);
        let s1: Vec<Vec<f32>> = pb.suffix[0].iter().map(|s| head_mean(s, 4)).collect();
        let refs1: Vec<&[f32]> = s1.iter().map(|s| s.as_slice()).collect();
        let one = TokenLayout {
            prefix_heads: 1,
            suffix_heads: 1,
            ..layout
        };
        let a = layer_matrix(&one, &pre1, &refs1, &pb.valid).unwrap();
        let b = &build_layers(&pb)[0];
        for i in 0..11 {
            for j in 0..11 {
                assert!((a.get(i, j) - b.get(i, j)).abs() < 1e-6);
            }
        }
        // Mixed: head-averaged prefix, full suffix heads.
        let mixed = TokenLayout {
            prefix_heads: 1,
            ..layout
        };
        let refs: Vec<&[f32]> = pb.suffix[0].iter().map(|s| s.as_slice()).collect();
        let c = layer_matrix(&mixed, &pre1, &refs, &pb.valid).unwrap();
        for i in 0..11 {
            for j in 0..11 {
                assert!((c.get(i, j) - b.get(i, j)).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn dropping_invalid_equals_never_having_them() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(77);
        let (heads, p, sx) = (2usize, 14usize, 5usize);
        let n = p + sx;
        // Invalid: a masked "camera" block 4..8, a padded text token 13, a padded suffix token 18.
        let invalid = [4usize, 5, 6, 7, 13, 18];
        let layout = TokenLayout::new(heads, p, sx);
        let pb = random_problem(&mut rng, layout, 5, 3, mask_with_invalid(n, &invalid));
        let ls = build_layers(&pb);

        // The same problem with the invalid tokens physically removed.
        let keep_p: Vec<usize> = (0..p).filter(|i| !invalid.contains(i)).collect();
        let keep_s: Vec<usize> = (0..sx).filter(|i| !invalid.contains(&(p + i))).collect();
        let keep_all: Vec<usize> = (0..n).filter(|i| !invalid.contains(i)).collect();
        let (p2, sx2) = (keep_p.len(), keep_s.len());
        let n2 = p2 + sx2;
        let layout2 = TokenLayout::new(heads, p2, sx2);
        let mut small_layers = Vec::new();
        for (pre, steps) in pb.prefix.iter().zip(&pb.suffix) {
            let mut pre2 = Vec::new();
            for h in 0..heads {
                for &q in &keep_p {
                    for &k in &keep_p {
                        pre2.push(pre[(h * p + q) * p + k]);
                    }
                }
            }
            let steps2: Vec<Vec<f32>> = steps
                .iter()
                .map(|st| {
                    let mut s2 = Vec::new();
                    for h in 0..heads {
                        for &s in &keep_s {
                            for &k in &keep_all {
                                s2.push(st[(h * sx + s) * n + k]);
                            }
                        }
                    }
                    s2
                })
                .collect();
            let refs: Vec<&[f32]> = steps2.iter().map(|s| s.as_slice()).collect();
            small_layers.push(layer_matrix(&layout2, &pre2, &refs, &vec![true; n2]).unwrap());
        }
        let rows_full: Vec<usize> = keep_all.iter().copied().filter(|&i| i >= p).collect();
        let rows_small: Vec<usize> = (p2..n2).collect();
        let a = rollout_rows(&ls, &rows_full).unwrap();
        let b = rollout_rows(&small_layers, &rows_small).unwrap();
        for (&rf, &rs) in rows_full.iter().zip(&rows_small) {
            let ra = a.row(rf).unwrap();
            let rb = b.row(rs).unwrap();
            for (cs, &cf) in keep_all.iter().enumerate() {
                assert!((ra[cf] - rb[cs]).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn planted_pattern_peaks_at_planted_patch() {
        // 2 views × (1 register + 4×4 patches) + 3 text tokens; suffix = state + 4 actions.
        let grid = 4;
        let views = view_patch_columns(2, 1, grid * grid);
        assert_eq!(views, vec![1..17, 18..34]);
        let p = 2 * 17 + 3;
        let sx = 5;
        let n = p + sx;
        let layout = TokenLayout::new(2, p, sx);
        let planted = views[1].start + 2 * grid + 3; // view 1, patch (2, 3)
        let uniform_prefix = vec![1.0 / p as f32; 2 * p * p];
        let mut suffix = vec![0.0f32; 2 * sx * n];
        for h in 0..2 {
            for s in 0..sx {
                let row = &mut suffix[(h * sx + s) * n..(h * sx + s + 1) * n];
                let visible = if s == 0 { p + 1 } else { n };
                for v in row.iter_mut().take(visible) {
                    *v = 0.1 / visible as f32;
                }
                if s > 0 {
                    row[planted] += 0.9;
                } else {
                    row[p] += 0.9;
                }
            }
        }
        let layers: Vec<LayerMatrix> = (0..6)
            .map(|_| layer_matrix(&layout, &uniform_prefix, &[&suffix], &vec![true; n]).unwrap())
            .collect();
        let act: Vec<usize> = action_rows(p, 1, 3).collect();
        assert_eq!(act, vec![p + 1, p + 2, p + 3]);
        let rr = rollout_rows(&layers, &act).unwrap();
        let maps = saliency(&rr, &act, &views, grid).unwrap();
        assert_eq!(maps.len(), 2);
        let (imax, vmax) = maps[1]
            .values
            .iter()
            .enumerate()
            .fold((0, f32::MIN), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
        assert_eq!(imax, 2 * grid + 3);
        assert!(maps[0].values.iter().all(|&v| v < vmax));
        // The saliency is the plain average of the selected rows' patch columns.
        let manual: f64 = act
            .iter()
            .map(|&r| rr.row(r).unwrap()[planted])
            .sum::<f64>()
            / 3.0;
        assert!((f64::from(vmax) - manual).abs() < 1e-6);
    }

    #[test]
    fn saliency_excludes_registers_and_other_columns() {
        // A rollout row with mass only on a register column and text gives an all-zero map.
        let rr = RolloutRows {
            rows: vec![10],
            n: 12,
            values: {
                let mut v = vec![0.0; 12];
                // Layout: [reg 0, patches 1..5, reg 5, patches 6..10, text 10, 11].
                v[0] = 0.25; // register of view 0
                v[5] = 0.25; // register of view 1
                v[10] = 0.5; // text
                v
            },
        };
        let maps = saliency(&rr, &[10], &view_patch_columns(2, 1, 4), 2).unwrap();
        assert!(maps.iter().all(|m| m.values.iter().all(|&v| v == 0.0)));
    }

    #[test]
    #[allow(clippy::single_range_in_vec_init)] // one view = one patch range
    fn errors() {
        let layout = TokenLayout::new(1, 2, 1);
        let pre = [0.5f32, 0.5, 0.5, 0.5];
        let suf = [0.3f32, 0.3, 0.4];
        let v = [true; 3];
        assert!(layer_matrix(&layout, &pre, &[&suf], &v).is_ok());
        assert!(matches!(
            layer_matrix(&layout, &pre[..3], &[&suf], &v),
            Err(RolloutError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            layer_matrix(&layout, &pre, &[&suf[..2]], &v),
            Err(RolloutError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            layer_matrix(&layout, &pre, &[&suf], &v[..2]),
            Err(RolloutError::ShapeMismatch { .. })
        ));
        assert_eq!(
            layer_matrix(&layout, &pre, &[], &v),
            Err(RolloutError::NoSteps)
        );
        let nan = [0.3f32, f32::NAN, 0.4];
        assert!(matches!(
            layer_matrix(&layout, &pre, &[&nan], &v),
            Err(RolloutError::Invalid(InvalidRollout::NonFiniteAttention {
                pass: AttentionPass::Suffix,
                row: 2,
                col: 1,
                ..
            }))
        ));
        // A NaN in a dropped column is never read.
        assert!(layer_matrix(&layout, &pre, &[&nan], &[true, false, true]).is_ok());
        let neg = [-0.5f32, 0.5, 0.5, 0.5];
        assert_eq!(
            layer_matrix(&layout, &neg, &[&suf], &v),
            Err(RolloutError::Invalid(InvalidRollout::NegativeAttention {
                pass: AttentionPass::Prefix,
                head: 0,
                row: 0,
                col: 0,
                value: -0.5,
            }))
        );
        let l0 = layer_matrix(&layout, &pre, &[&suf], &v).unwrap();
        let l1 = layer_matrix(&layout, &pre, &[&suf], &[true, false, true]).unwrap();
        assert_eq!(rollout_rows(&[], &[0]), Err(RolloutError::NoLayers));
        assert_eq!(
            rollout_rows(&[l0.clone(), l1.clone()], &[0]),
            Err(RolloutError::LayerMismatch(1))
        );
        assert!(matches!(
            rollout_rows(std::slice::from_ref(&l1), &[1]),
            Err(RolloutError::BadToken { index: 1, .. })
        ));
        assert!(matches!(
            rollout_rows(std::slice::from_ref(&l0), &[3]),
            Err(RolloutError::BadToken { index: 3, .. })
        ));
        let rr = rollout_rows(&[l0], &[2]).unwrap();
        assert_eq!(
            saliency(&rr, &[1], &[0..1], 1),
            Err(RolloutError::RowNotComputed(1))
        );
        assert!(matches!(
            saliency(&rr, &[2], &[0..2], 1),
            Err(RolloutError::BadPatchRange { .. })
        ));
        assert!(matches!(
            saliency(&rr, &[2], &[3..4], 1),
            Err(RolloutError::BadToken { .. })
        ));
        assert_eq!(
            saliency(&rr, &[], &[0..1], 1),
            Err(RolloutError::EmptySelection)
        );
    }
}
