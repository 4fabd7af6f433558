//! `models/manifest.json`: what `atvla demo train` produced and how.

use super::*;

/// `OUT/models/manifest.json`: what `atvla demo train` produced and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `quick`, `full` or `custom` (`atvla demo train`), or what assembled the models.
    pub setting: String,
    pub seed: u64,
    pub demos: u64,
    pub pretrain_steps: u64,
    pub eval_episodes: u64,
    pub eval_seed_start: u64,
    pub model: Pi0Config,
    /// The command that reproduces the models.
    pub command: String,
    pub models: Vec<ModelEntry>,
    /// How the models differ from `atvla demo train`'s, when something else assembled them
    /// (the report prints it under the header).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelEntry {
    pub variant: Mode,
    /// Policy directory, relative to the manifest.
    pub dir: String,
    /// Post-training updates after the from-scratch π0 (the variant's curriculum).
    pub curriculum_steps: u64,
    /// The calibrated τ (AtVLA).
    pub tau: Option<f64>,
}

impl Manifest {
    /// The model of variant `v`, if the manifest has one.
    pub fn entry(&self, v: Mode) -> Option<&ModelEntry> {
        self.models.iter().find(|e| e.variant == v)
    }
}

/// Reads `MODELS/manifest.json`.
pub fn read(models: &Path) -> Result<Manifest> {
    let p = models.join("manifest.json");
    if !p.is_file() {
        fail!(
            "{} has no manifest.json: pass --models DIR (the models `atvla demo train` wrote, \
             OUT/models), or run from the repository root, where demo/models holds the \
             committed ones",
            models.display()
        );
    }
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a demo manifest", p.display()))
}

/// A JSON file as `T`.
pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(p: &Path) -> Result<T> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}
