//! openpi-compatible websocket policy server.
//!
//! - [`policy`]: the [`Policy`] trait the model implements (model-space tensors only) and a
//!   [`StubPolicy`] for tests and load benchmarks.
//! - [`msgpack_numpy`]: openpi's msgpack-numpy wire codec.
//! - [`adapter`]: embodiment adapters as data (request keys → camera slots, state, prompt;
//!   normalisation; delta actions), with `libero`, `aloha` and `droid` presets.
//! - [`norm`]: openpi `norm_stats.json` and z-score / quantile normalisation.
//! - [`server`]: the axum server (`/healthz` plus a websocket on every other path) with limits.
//!
//! ```no_run
//! use std::sync::Arc;
//! use atvla_serve::{serve, Adapter, ServerConfig, StubPolicy};
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! let adapter = Adapter::preset("libero")?;
//! serve(ServerConfig::default(), Arc::new(StubPolicy::new(50, 32)), adapter).await?;
//! # Ok(()) }
//! ```

pub mod adapter;
pub mod msgpack_numpy;
pub mod norm;
pub mod policy;
pub mod server;

pub use adapter::{Adapter, AdapterError, AdapterSpec, RequestError};
pub use norm::{NormMode, NormStats};
pub use policy::{
    CameraImage, ModelInput, ModelOutput, Policy, PolicyError, StubFailure, StubPolicy,
};
pub use server::{serve, ServeError, Server, ServerConfig};
