//! The paper's variants (Tables 1–2), one enum for the policy, the curriculum, the CLI and the
//! reports.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A policy variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Base π0: one chunk, no gate (the checkpoint decides whether registers exist).
    Pi0,
    /// π0 + Registers: as `Pi0`, but the model must carry register tokens.
    Registers,
    /// π0 + Cropping: refine with a box that is not the policy's own attention (an external
    /// detector, or the ground truth as an oracle).
    ExternalCrop,
    /// Full AtVLA: K samples, gate, rollout, window search, crop refinement.
    Atvla,
}

impl Mode {
    pub const ALL: [Mode; 4] = [Mode::Pi0, Mode::Registers, Mode::ExternalCrop, Mode::Atvla];

    /// The name in run directories, tables, JSON and `--mode`.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Pi0 => "pi0",
            Mode::Registers => "registers",
            Mode::ExternalCrop => "external-crop",
            Mode::Atvla => "atvla",
        }
    }

    /// One line for help texts.
    pub fn summary(self) -> &'static str {
        match self {
            Mode::Pi0 => "base π0: one chunk, no gate",
            Mode::Registers => "π0 + registers: as pi0, the checkpoint must carry register tokens",
            Mode::ExternalCrop => "π0 + cropping: refine at a box the caller gives on every call",
            Mode::Atvla => {
                "full AtVLA: K samples, gate on U_t > τ, attention-guided crop refinement"
            }
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not a [`Mode`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown mode `{0}` (one of: pi0, registers, external-crop, atvla)")]
pub struct UnknownMode(pub String);

impl FromStr for Mode {
    type Err = UnknownMode;

    fn from_str(s: &str) -> Result<Self, UnknownMode> {
        Mode::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| UnknownMode(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_match_the_json_spelling() {
        for m in Mode::ALL {
            assert_eq!(m.name().parse::<Mode>(), Ok(m));
            assert_eq!(serde_json::to_string(&m).unwrap(), format!("\"{m}\""));
            assert_eq!(
                serde_json::from_str::<Mode>(&format!("\"{m}\"")).unwrap(),
                m
            );
        }
        assert_eq!(
            "external_crop".parse::<Mode>(),
            Err(UnknownMode("external_crop".into()))
        );
    }
}
