//! # routerlt-learn — the learned parts of RouteRLT, on burn
//!
//! Stage 1 [`vla`] (the embedded SmolVLA-shaped generalist, behaviour cloning), stage 2 [`encoder`] (the RL-token
//! representation encoder), stage 3 [`specialist`] (chunked actor–critic, offline → online), stage 4 [`router`]
//! (phase selector fitting and stabilizer grid search). Checkpoints are `model.safetensors` + `config.json`
//! ([`checkpoint`]).

pub mod checkpoint;
pub mod encoder;
mod error;
pub mod kernels;
pub mod limits;
pub mod replay;
pub mod router;
pub mod shard;
pub mod specialist;
pub mod tokenizer;
pub mod vla;

pub use error::Error;

/// burn's device type, re-exported so that callers passing a device down need no burn dependency of their own.
pub use burn::tensor::Device;

/// The device every model runs on: burn's flex CPU backend, without autodiff.
///
/// This is the one place that picks it. The binary calls it once per command or stage and passes the device
/// down; training entry points enable autodiff on the device they are given, loaders and inference use it as an
/// inference device. Code with no caller to receive a device from (the parameter-budget check of a config's
/// lazy skeleton, tests and benches) calls it directly.
pub fn default_device() -> Device {
    Device::flex()
}
