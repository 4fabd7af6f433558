//! Invalid rollouts (Appendix "Invalid Rollout Handling"): the cases in which crop refinement is
//! skipped and the policy executes the base-path action.
//!
//! One type carries the reason from where it is detected ([`crate::policy::rollout`] for the
//! attention itself, [`crate::policy::window`] for the saliency and the box) to the diagnostics
//! and the wire. It is a value, not a failure: bugs and misconfiguration are `Error::Internal`.

use serde::ser::{Serialize, SerializeStruct, Serializer};
use thiserror::Error;

use crate::data::image::PixelBox;

/// Which attention pass an entry of the rollout came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionPass {
    /// The single prefix pass (prefix rows of the square matrix).
    Prefix,
    /// A captured denoising step (suffix rows).
    Suffix,
}

impl std::fmt::Display for AttentionPass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            AttentionPass::Prefix => "prefix",
            AttentionPass::Suffix => "suffix",
        })
    }
}

/// Why a rollout gave no crop. Serialised as `{"kind": "<snake_case>", "message": "<text>"}`
/// with a `kind` that stays stable across releases.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum InvalidRollout {
    /// An attention probability entering the rollout is NaN or infinite ("the saliency map
    /// contains non-finite values": a non-finite entry makes the product non-finite).
    #[error(
        "{pass} attention probability {value} (head {head}, row {row}, col {col}) is not finite"
    )]
    NonFiniteAttention {
        pass: AttentionPass,
        head: usize,
        row: usize,
        col: usize,
        value: f32,
    },
    /// An attention probability entering the rollout is negative (not a softmax output).
    #[error(
        "{pass} attention probability {value} (head {head}, row {row}, col {col}) is negative"
    )]
    NegativeAttention {
        pass: AttentionPass,
        head: usize,
        row: usize,
        col: usize,
        value: f32,
    },
    /// The saliency map contains a NaN or infinity.
    #[error("saliency of view {view} is non-finite at index {index}")]
    NonFiniteSaliency { view: usize, index: usize },
    /// Every view's total attention mass is below `ε`.
    #[error("total saliency mass {max_mass} of every view is below {eps}")]
    LowMass { max_mass: f64, eps: f64 },
    /// Window search produced no finite candidate score (e.g. every ring is empty).
    #[error("window search produced no finite candidate score")]
    NoFiniteCandidate,
    /// After padding and clipping, the box is empty or lies outside the image content
    /// (e.g. entirely in the resize padding).
    #[error("view {view}: box {box_input} is degenerate or outside the image after clipping")]
    DegenerateBox { view: usize, box_input: PixelBox },
    /// The final crop is smaller than the minimum side (input-frame pixels).
    #[error("view {view}: final crop side {side} px is below {min_side} px (input frame)")]
    TooSmall {
        view: usize,
        side: f64,
        min_side: f64,
    },
}

impl InvalidRollout {
    /// The stable snake_case name of the rule that was violated (the wire's `kind`).
    pub fn kind(&self) -> &'static str {
        match self {
            InvalidRollout::NonFiniteAttention { .. } => "non_finite_attention",
            InvalidRollout::NegativeAttention { .. } => "negative_attention",
            InvalidRollout::NonFiniteSaliency { .. } => "non_finite_saliency",
            InvalidRollout::LowMass { .. } => "low_mass",
            InvalidRollout::NoFiniteCandidate => "no_finite_candidate",
            InvalidRollout::DegenerateBox { .. } => "degenerate_box",
            InvalidRollout::TooSmall { .. } => "too_small",
        }
    }
}

impl Serialize for InvalidRollout {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut st = s.serialize_struct("InvalidRollout", 2)?;
        st.serialize_field("kind", self.kind())?;
        st.serialize_field("message", &self.to_string())?;
        st.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serialises_kind_and_message() {
        let r = InvalidRollout::TooSmall {
            view: 1,
            side: 33.6,
            min_side: 56.0,
        };
        assert_eq!(
            serde_json::to_value(&r).unwrap(),
            serde_json::json!({
                "kind": "too_small",
                "message": "view 1: final crop side 33.6 px is below 56 px (input frame)"
            })
        );
        let r = InvalidRollout::DegenerateBox {
            view: 0,
            box_input: PixelBox::new(1.0, 2.0, 1.0, 4.5),
        };
        assert_eq!(
            r.to_string(),
            "view 0: box [1, 2, 1, 4.5] is degenerate or outside the image after clipping"
        );
        let r = InvalidRollout::NonFiniteAttention {
            pass: AttentionPass::Suffix,
            head: 0,
            row: 2,
            col: 1,
            value: f32::NAN,
        };
        let v = serde_json::to_value(&r).unwrap();
        assert_eq!(v["kind"], "non_finite_attention");
        assert!(v["message"]
            .as_str()
            .unwrap()
            .starts_with("suffix attention"));
    }

    #[test]
    fn kinds_are_distinct() {
        let all = [
            InvalidRollout::NonFiniteAttention {
                pass: AttentionPass::Prefix,
                head: 0,
                row: 0,
                col: 0,
                value: f32::INFINITY,
            },
            InvalidRollout::NegativeAttention {
                pass: AttentionPass::Prefix,
                head: 0,
                row: 0,
                col: 0,
                value: -1.0,
            },
            InvalidRollout::NonFiniteSaliency { view: 0, index: 0 },
            InvalidRollout::LowMass {
                max_mass: 0.0,
                eps: 1e-6,
            },
            InvalidRollout::NoFiniteCandidate,
            InvalidRollout::DegenerateBox {
                view: 0,
                box_input: PixelBox::new(0.0, 0.0, 0.0, 0.0),
            },
            InvalidRollout::TooSmall {
                view: 0,
                side: 1.0,
                min_side: 56.0,
            },
        ];
        let mut kinds: Vec<&str> = all.iter().map(InvalidRollout::kind).collect();
        kinds.sort_unstable();
        kinds.dedup();
        assert_eq!(kinds.len(), all.len());
    }
}
