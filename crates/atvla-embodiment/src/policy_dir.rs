//! A trained policy as one self-describing directory: what it needs beside its weights to be
//! served as it was trained, so `atvla serve --checkpoint DIR` is the whole command (as LeRobot's
//! `--policy.path` names a directory that carries its config).
//!
//! ```text
//! DIR/model.safetensors, atvla.json, config.json   weights and sizes (written by the trainer)
//! DIR/embodiment.json   the embodiment it was trained with: cameras, state, actions, normalisation
//!                       mode, h, D_tr, K, and τ once `atvla calibrate` has set it; the stats by
//!                       reference (`norm_stats_in_checkpoint: ["norm_stats.json"]`)
//! DIR/norm_stats.json   the openpi stats it was trained with
//! DIR/policy.json       [`PolicyManifest`]: the normalisation mode and SHA-256 of those stats,
//!                       the prompt style and the tokenizer file
//! DIR/tokenizer.json
//! ```
//!
//! The two most reported causes of a π0 deployment at 0 % are normalisation that changed between
//! training and serving (openpi PR #971, lerobot #3247) and an execution horizon that silently
//! reset; the manifest records the first ([`PolicyDir::check_stats`]) and `embodiment.json` the
//! second, so a server can refuse a mismatch at start-up instead of acting on it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::{Embodiment, EmbodimentError, EmbodimentSpec, NormMode, NormStats};

/// The manifest's file name.
pub const POLICY_FILE: &str = "policy.json";
/// The embodiment spec's file name.
pub const EMBODIMENT_FILE: &str = "embodiment.json";
/// The normalisation stats' file name (openpi's).
pub const NORM_STATS_FILE: &str = "norm_stats.json";
/// The tokenizer's file name.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// The manifest's format version.
pub const FORMAT: u32 = 1;

/// Prompt styles a manifest may name (`atvla::data::tokenizer::PromptStyle`).
pub const PROMPT_STYLES: &[&str] = &["openpi", "lerobot"];

/// `DIR/policy.json`: what the policy was trained with that the weights do not say.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyManifest {
    /// [`FORMAT`].
    pub format: u32,
    /// The normalisation of state and actions in training.
    pub normalization: NormMode,
    /// [`stats_sha256`] of the stats used in training (`DIR/norm_stats.json` as written).
    pub norm_stats_sha256: String,
    /// How prompts were tokenized (`openpi` or `lerobot`).
    pub prompt_style: String,
    /// The tokenizer file inside the directory, if one was written.
    pub tokenizer: Option<String>,
}

/// A policy directory's description does not hold together, or does not match what a command
/// was asked to use.
#[derive(Debug, thiserror::Error)]
pub enum PolicyDirError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// A file does not parse or is inconsistent.
    #[error("{path}: {reason}")]
    Invalid {
        /// File path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The embodiment spec or the stats are invalid.
    #[error(transparent)]
    Embodiment(#[from] EmbodimentError),
    /// The stats or normalisation to be used differ from those of training.
    #[error(
        "{what} differ from the policy's training: {dir}/policy.json records {recorded}, the \
         command would use {given} ({source_of_given}); serving with other normalisation moves \
         every state and action (pass --allow-stats-mismatch if that is meant)"
    )]
    StatsMismatch {
        /// `normalisation stats` or `normalisation mode`.
        what: &'static str,
        /// The policy directory.
        dir: String,
        /// What the manifest records.
        recorded: String,
        /// What the command would use.
        given: String,
        /// Where the command's value comes from.
        source_of_given: String,
    },
}

fn io(path: &Path, source: std::io::Error) -> PolicyDirError {
    PolicyDirError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn invalid(path: &Path, reason: impl Into<String>) -> PolicyDirError {
    PolicyDirError::Invalid {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

/// SHA-256 (hex) of `stats` in their canonical JSON form: the values, not the file's layout, so
/// re-indenting `norm_stats.json` keeps the hash and editing a number changes it.
pub fn stats_sha256(stats: &NormStats) -> String {
    // Serialising a plain struct of f64 vectors cannot fail.
    let bytes = serde_json::to_vec(stats).unwrap_or_default();
    let digest = Sha256::digest(&bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The spec a policy directory stores: `spec` with its stats by reference to
/// `DIR/norm_stats.json` (never inline, never a path outside the directory) and τ cleared, since a
/// τ calibrated for other weights does not hold for these (`atvla calibrate` sets it again).
pub fn exported_spec(spec: &EmbodimentSpec) -> EmbodimentSpec {
    let mut s = spec.clone();
    s.norm_stats = None;
    s.norm_stats_path = None;
    s.norm_stats_in_checkpoint = vec![PathBuf::from(NORM_STATS_FILE)];
    s.atvla.tau = None;
    s
}

/// The files that make a directory self-describing, as `(file name, bytes)`, for the writer to
/// store (the trainer writes them synced, beside the weights and `norm_stats.json`).
pub fn files(
    spec: &EmbodimentSpec,
    stats: &NormStats,
    prompt_style: &str,
    tokenizer: bool,
) -> Result<Vec<(&'static str, Vec<u8>)>, PolicyDirError> {
    if !PROMPT_STYLES.contains(&prompt_style) {
        return Err(invalid(
            Path::new(POLICY_FILE),
            format!("prompt style `{prompt_style}` is not one of {PROMPT_STYLES:?}"),
        ));
    }
    let spec = exported_spec(spec);
    let manifest = PolicyManifest {
        format: FORMAT,
        normalization: spec.normalization,
        norm_stats_sha256: stats_sha256(stats),
        prompt_style: prompt_style.to_string(),
        tokenizer: tokenizer.then(|| TOKENIZER_FILE.to_string()),
    };
    Ok(vec![
        (EMBODIMENT_FILE, pretty(&spec)),
        (POLICY_FILE, pretty(&manifest)),
    ])
}

/// Pretty JSON with a final newline (specs and manifests serialise infallibly).
fn pretty<T: Serialize>(v: &T) -> Vec<u8> {
    let mut out = serde_json::to_vec_pretty(v).unwrap_or_default();
    out.push(b'\n');
    out
}

/// A policy directory that describes itself (it has `policy.json`).
#[derive(Debug, Clone)]
pub struct PolicyDir {
    /// The directory.
    pub dir: PathBuf,
    /// `DIR/policy.json`.
    pub manifest: PolicyManifest,
}

impl PolicyDir {
    /// Reads `dir`'s manifest; `Ok(None)` when the directory has none (an export from before
    /// manifests, or a checkpoint from elsewhere), so callers fall back to their flags.
    pub fn open(dir: &Path) -> Result<Option<Self>, PolicyDirError> {
        let path = dir.join(POLICY_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
        let manifest: PolicyManifest =
            serde_json::from_str(&text).map_err(|e| invalid(&path, e.to_string()))?;
        if manifest.format != FORMAT {
            return Err(invalid(
                &path,
                format!(
                    "format {} (this build reads format {FORMAT})",
                    manifest.format
                ),
            ));
        }
        if !PROMPT_STYLES.contains(&manifest.prompt_style.as_str()) {
            return Err(invalid(
                &path,
                format!(
                    "prompt_style `{}` is not one of {PROMPT_STYLES:?}",
                    manifest.prompt_style
                ),
            ));
        }
        for f in [EMBODIMENT_FILE, NORM_STATS_FILE] {
            if !dir.join(f).is_file() {
                return Err(invalid(
                    &path,
                    format!("the directory lacks {f}, which a described policy carries"),
                ));
            }
        }
        Ok(Some(Self {
            dir: dir.to_path_buf(),
            manifest,
        }))
    }

    /// `DIR/embodiment.json`.
    pub fn embodiment_path(&self) -> PathBuf {
        self.dir.join(EMBODIMENT_FILE)
    }

    /// `DIR/norm_stats.json`.
    pub fn norm_stats_path(&self) -> PathBuf {
        self.dir.join(NORM_STATS_FILE)
    }

    /// The embodiment the policy was trained with (and calibrated for, once τ is set), without
    /// stats attached: the caller attaches the ones it serves with and checks them
    /// ([`PolicyDir::check_stats`]).
    pub fn embodiment(&self) -> Result<Embodiment, PolicyDirError> {
        let path = self.embodiment_path();
        let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
        let spec: EmbodimentSpec =
            serde_json::from_str(&text).map_err(|e| invalid(&path, e.to_string()))?;
        Ok(Embodiment::from_spec_in_dir(spec, &self.dir)?)
    }

    /// Refuses `stats` under `mode` unless they are the ones of training: the same normalisation
    /// mode and the same [`stats_sha256`]. `source` says where the command's stats come from.
    pub fn check_stats(
        &self,
        mode: NormMode,
        stats: Option<&NormStats>,
        source: &str,
    ) -> Result<(), PolicyDirError> {
        let m = &self.manifest;
        let dir = self.dir.display().to_string();
        if mode != m.normalization {
            return Err(PolicyDirError::StatsMismatch {
                what: "normalisation mode",
                dir,
                recorded: format!("{:?}", m.normalization).to_lowercase(),
                given: format!("{mode:?}").to_lowercase(),
                source_of_given: source.to_string(),
            });
        }
        let given = stats.map(stats_sha256);
        if given.as_deref() != Some(m.norm_stats_sha256.as_str()) {
            return Err(PolicyDirError::StatsMismatch {
                what: "normalisation stats",
                dir,
                recorded: format!("sha256 {}", m.norm_stats_sha256),
                given: given.map_or_else(|| "no stats".into(), |h| format!("sha256 {h}")),
                source_of_given: source.to_string(),
            });
        }
        Ok(())
    }

    /// Writes `params`'s τ (and its h, D_tr, K) into `DIR/embodiment.json`, replacing the file
    /// atomically (a kill leaves the old spec or the new one, never half of one).
    pub fn set_atvla(&self, params: crate::AtvlaParams) -> Result<Embodiment, PolicyDirError> {
        let path = self.embodiment_path();
        let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
        let mut spec: EmbodimentSpec =
            serde_json::from_str(&text).map_err(|e| invalid(&path, e.to_string()))?;
        spec.atvla = params;
        // Validates the parameters against the spec before anything is written.
        let emb = Embodiment::from_spec_in_dir(spec.clone(), &self.dir)?;
        let tmp = self.dir.join(format!(".{EMBODIMENT_FILE}.tmp"));
        std::fs::write(&tmp, pretty(&spec)).map_err(|e| io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| io(&path, e))?;
        Ok(emb)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{AtvlaParams, Stats};

    fn stats(x: f64) -> NormStats {
        let s = Stats {
            mean: vec![x, 0.0],
            std: vec![1.0, 1.0],
            q01: None,
            q99: None,
        };
        NormStats {
            state: Some(s.clone()),
            actions: Some(s),
        }
    }

    fn write_dir(dir: &Path, st: &NormStats) -> PolicyDir {
        let spec = Embodiment::load("tabletop").unwrap().spec().clone();
        for (name, bytes) in files(&spec, st, "openpi", false).unwrap() {
            std::fs::write(dir.join(name), bytes).unwrap();
        }
        let wrapped = serde_json::json!({ "norm_stats": st });
        std::fs::write(dir.join(NORM_STATS_FILE), wrapped.to_string()).unwrap();
        PolicyDir::open(dir).unwrap().unwrap()
    }

    #[test]
    fn the_hash_follows_the_values_not_the_layout() {
        let a = stats(0.5);
        let text = serde_json::to_string_pretty(&serde_json::json!({ "norm_stats": a })).unwrap();
        let compact = serde_json::to_string(&serde_json::json!({ "norm_stats": a })).unwrap();
        let h = |t: &str| stats_sha256(&NormStats::from_json_str(t).unwrap());
        assert_eq!(h(&text), h(&compact));
        assert_eq!(h(&text), stats_sha256(&a));
        assert_ne!(stats_sha256(&stats(0.5000001)), stats_sha256(&a));
        assert_eq!(stats_sha256(&a).len(), 64);
    }

    #[test]
    fn a_written_directory_reads_back_with_its_embodiment_and_refuses_other_stats() {
        let tmp = tempfile::tempdir().unwrap();
        let st = stats(0.25);
        let pd = write_dir(tmp.path(), &st);
        assert_eq!(pd.manifest.prompt_style, "openpi");
        assert_eq!(pd.manifest.normalization, NormMode::Zscore);
        let emb = pd.embodiment().unwrap();
        assert_eq!(emb.name(), "tabletop");
        assert_eq!(emb.atvla().tau, None);
        // The stats are referenced, found in the directory, not copied into the spec.
        assert_eq!(
            emb.norm_stats_in(tmp.path()),
            Some(tmp.path().join(NORM_STATS_FILE))
        );
        pd.check_stats(NormMode::Zscore, Some(&st), "DIR").unwrap();
        let e = pd
            .check_stats(NormMode::Zscore, Some(&stats(0.3)), "--norm-stats x.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains(&stats_sha256(&st)), "{e}");
        assert!(e.contains(&stats_sha256(&stats(0.3))), "{e}");
        assert!(e.contains("--norm-stats x.json"), "{e}");
        let e = pd.check_stats(NormMode::Quantile, Some(&st), "--embodiment q");
        assert!(
            e.unwrap_err().to_string().contains("normalisation mode"),
            "mode mismatch named"
        );
        assert!(pd.check_stats(NormMode::Zscore, None, "none").is_err());
    }

    #[test]
    fn calibration_sets_tau_in_the_directory_and_an_invalid_one_leaves_it() {
        let tmp = tempfile::tempdir().unwrap();
        let pd = write_dir(tmp.path(), &stats(0.0));
        let p = AtvlaParams {
            tau: Some(0.75),
            ..pd.embodiment().unwrap().atvla().clone()
        };
        pd.set_atvla(p.clone()).unwrap();
        assert_eq!(pd.embodiment().unwrap().atvla(), &p);
        let bad = AtvlaParams {
            translational_dims: vec![9],
            ..p.clone()
        };
        assert!(pd.set_atvla(bad).is_err());
        assert_eq!(pd.embodiment().unwrap().atvla(), &p, "file unchanged");
    }

    #[test]
    fn exported_specs_never_carry_tau_or_outside_stats() {
        let mut spec = Embodiment::load("libero").unwrap().spec().clone();
        spec.atvla.tau = Some(1.0);
        spec.norm_stats_path = Some("/elsewhere/norm_stats.json".into());
        let s = exported_spec(&spec);
        assert_eq!(s.atvla.tau, None);
        assert_eq!(s.norm_stats_path, None);
        assert_eq!(
            s.norm_stats_in_checkpoint,
            vec![PathBuf::from(NORM_STATS_FILE)]
        );
    }

    #[test]
    fn a_broken_manifest_is_named() {
        let tmp = tempfile::tempdir().unwrap();
        assert!(PolicyDir::open(tmp.path()).unwrap().is_none());
        std::fs::write(tmp.path().join(POLICY_FILE), "{\"format\": 1}").unwrap();
        let e = PolicyDir::open(tmp.path()).unwrap_err().to_string();
        assert!(e.contains("policy.json"), "{e}");
        write_dir(tmp.path(), &stats(0.0));
        std::fs::remove_file(tmp.path().join(EMBODIMENT_FILE)).unwrap();
        let e = PolicyDir::open(tmp.path()).unwrap_err().to_string();
        assert!(e.contains("embodiment.json"), "{e}");
    }
}
