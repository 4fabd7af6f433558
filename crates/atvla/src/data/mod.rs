//! Observation preprocessing: images, prompts, state, and the `infer` inputs file.

pub mod batch;
pub mod image;
pub mod tokenizer;
