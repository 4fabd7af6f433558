//! LeRobot datasets (codebase v3.0 and v2.x) read exactly as `lerobot==0.6.1` reads them,
//! written in v3.0, loaded on worker threads, and summarised into openpi's and LeRobot's
//! normalisation statistics.

pub mod boxes;
mod cache;
pub mod chunk;
pub mod dataset;
pub mod error;
pub mod export;
pub mod image;
pub mod info;
pub mod keymap;
pub mod loader;
pub mod meta;
pub mod render;
pub mod stats;
pub mod summary;
pub mod table;
pub mod video;
pub mod writer;

pub use atvla_types::{PixelBox, RgbImage};
pub use dataset::{LeRobotDataset, Sample, SampleSpec, Values};
pub use error::{DatasetError, Result};
