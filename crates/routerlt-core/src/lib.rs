//! # routerlt-core — the RouteRLT runtime contract
//!
//! Algorithm 1 of the RouteRLT paper as a library a robot stack embeds at control rate: the controller bank 𝒞,
//! action chunks, the action-boundary manager ([`ActionQueue`]), the three-phase [`Stabilizer`], the causal
//! [`LatentWindow`], the traits every pluggable part implements ([`Generalist`], [`Specialist`],
//! [`PhaseSelector`], [`Env`]), [`Runtime::step`], the JSON-lines [`EpisodeTrace`] and the [`metrics`] the paper
//! reports.
//!
//! This crate has no ML framework and no physics: models, simulators and remote bridges depend on it, never the
//! reverse.
#![warn(missing_docs)]

mod chunk;
mod controller;
mod env;
mod error;
pub mod metrics;
mod policy;
mod queue;
mod rollout;
mod runtime;
mod selectors;
mod spread;
mod stabilizer;
mod trace;
mod window;

pub use chunk::ActionChunk;
pub use controller::ControllerId;
pub use env::{
    CameraSpec, Env, EnvError, EnvSpec, Image, Observation, ResetOptions, StageFlags, Step, StepInfo, check_action,
};
pub use error::ConfigError;
pub use policy::{
    ControllerError, Encoding, Generalist, GeneralistSpec, PhaseSelector, PrefixTokens, SelectorInput, Specialist,
};
pub use queue::{ActionQueue, Provenance, ProvenanceViolation};
pub use rollout::{EpisodeSummary, RolloutError, StepContext, run_episode};
pub use runtime::{Controllers, Faults, Runtime, RuntimeConfig, RuntimeError, StepOutput};
pub use selectors::{ConstantSelector, PrivilegedSelector, ReferenceSpecialist, RuleSelector};
pub use spread::{SpreadError, SpreadStats, spread_over_endpoints};
pub use stabilizer::{Phase, Stabilizer, StabilizerParams};
pub use trace::{EpisodeTrace, PosteriorRecord, ProvenanceReport, TraceError, TraceRecord};
pub use window::{LatentWindow, MAX_WINDOW, validate_window, window_source_steps};
