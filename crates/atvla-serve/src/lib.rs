//! openpi-compatible websocket policy server.
//!
//! - [`policy`]: the [`Policy`] trait the model implements (model-space tensors only) and a
//!   [`StubPolicy`] for tests and load benchmarks.
//! - [`msgpack_numpy`]: openpi's msgpack-numpy wire codec.
//! - [`adapter`]: an [`Embodiment`] (from the candle-free `atvla-embodiment` crate: presets
//!   `libero`, `aloha`, `droid` or a JSON file) bound to the wire: request keys → camera slots,
//!   state, prompt; model actions → the reply.
//! - [`frame_peek`]: reads image headers from a raw frame so oversized images are refused before decoding.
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
pub mod frame_peek;
pub mod msgpack_numpy;
pub mod policy;
pub mod server;

pub use adapter::{Adapter, Prepared, RequestError};
pub use atvla_embodiment::{
    AtvlaParams, Embodiment, EmbodimentError, EmbodimentSpec, ImageError, NormMode, NormStats,
};
pub use policy::{
    ActionReply, ModelOutput, Observation, Policy, PolicyError, RgbImage, StubFailure, StubPolicy,
};
pub use server::{serve, ServeError, Server, ServerConfig};
