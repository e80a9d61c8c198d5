//! # routerlt-learn — the learned parts of RouteRLT, on burn
//!
//! Stage 1 [`vla`] (the embedded SmolVLA-shaped generalist, behaviour cloning), stage 2 [`encoder`] (the RL-token
//! representation encoder), stage 3 [`specialist`] (chunked actor–critic, offline → online), stage 4 [`router`]
//! (phase selector fitting and stabilizer grid search). Checkpoints are `model.safetensors` + `config.json`
//! ([`checkpoint`]).

pub mod checkpoint;
pub mod encoder;
mod error;
pub mod limits;
pub mod replay;
pub mod router;
pub mod shard;
pub mod specialist;
pub mod tokenizer;
pub mod vla;

pub use error::Error;
