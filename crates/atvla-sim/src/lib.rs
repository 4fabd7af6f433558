//! An embedded demonstration task for AtVLA, in Rust: "press the button on the red plate", a
//! seeded tabletop seen by one camera from above at 448×448, where finding the plate is easy and
//! the button that decides success is 3 px at the policy's 224 input; a scripted expert with
//! realistic noise that stops over the plate before its final move; and a recorder writing its
//! demonstrations as a LeRobot v3.0 dataset with the task-relevant box b^gt of every frame.
//!
//! - [`scene`]: the fixed task definition (plates, button, instruction) and the colour of a world point.
//! - [`render`]: the camera as a view of the scene.
//! - [`env`](mod@env): `Env::reset(seed)` → [`env::SimFrame`], `Env::step(action)` → [`env::StepResult`].
//! - [`expert`]: the scripted expert.
//! - [`record`]: `record_demos` → a LeRobot dataset plus `boxes.jsonl` in the `atvla_dataset::boxes` format.

pub mod env;
pub mod expert;
pub mod record;
pub mod render;
pub mod scene;

pub use env::{Env, Progress, SimFrame, Start, StepResult};
pub use expert::{Expert, ExpertConfig};
pub use record::{record_demos, RecordConfig, RecordSummary};
pub use scene::Scene;

use std::path::PathBuf;

/// The prompt tokenizer of the demo's policies (`tokenizer.json`, written into every model
/// `atvla demo train` starts from): a 512-piece BPE with the structure of PaliGemma's tokenizer
/// (no pre-tokenizer, byte fallback, `<bos>` template), trained by
/// `scripts/golden/gen_tokenizer_fixture.py`; it holds [`scene::INSTRUCTION`] in fewer tokens
/// than the demo model's prompt length. The committed demo models were trained with these
/// bytes, so a rerun of `demo train` tokenizes their prompts as they were.
pub const TOKENIZER_JSON: &[u8] = include_bytes!("../assets/tokenizer.json");

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the episode is over after {steps} steps: reset before stepping again")]
    EpisodeOver { steps: usize },
    #[error("action[{index}] is {value}, not a finite number")]
    BadAction { index: usize, value: f32 },
    #[error("no seeds to record")]
    NoSeeds,
    #[error("a rendering thread panicked")]
    RenderPanicked,
    #[error("the expert failed all {0} episodes: nothing to record")]
    NothingRecorded(usize),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Dataset(#[from] atvla_dataset::DatasetError),
}
