//! Stage 4: the latent-space phase router (paper §III "Latent-Space Phase Router", Algorithm 1 "Router fitting").
//!
//! * [`window`]: causal windows Z_t = [z_{t-(W-1)Δ}; …; z_t] built from per-episode latent sequences exactly as
//!   core's `LatentWindow` builds them at deployment.
//! * [`standardize`]: input standardization fitted on training single latents and stored with the weights.
//! * [`net`]: f_φ as a burn module (shared Linear(d_z → 64) + ReLU tied across the W positions, concatenation →
//!   one logit or a |𝒞|-way softmax).
//! * [`selector`]: the framework-free deploy-time f_φ implementing [`routerlt_core::PhaseSelector`].
//! * [`fit`]: class-balanced BCE / CE with Adam and early stopping on validation AUPRC.
//! * [`grid`]: stabilizer selection — replay validation posteriors through every η of a grid.
//! * [`io`]: `model.safetensors` + `config.json` of a fitted router.
//! * [`analysis`]: the routing analysis of §V from episode traces.
//! * [`collect`]: routing-label rollouts under privileged routing with the specialists frozen.
//! * [`dataset`]: turning routing-dataset rows into train/validation windows.
//! * [`train`]: stage 4 end to end, producing everything `RUN/router/` holds.
//! * [`relabel`]: router labels from the deployed policy — rollouts of the fitted RouteRLT labelled with the
//!   privileged phase of the states they reach, added to the routing set, f_φ and η refitted, N rounds.

pub mod analysis;
pub mod collect;
pub mod dataset;
pub mod fit;
pub mod grid;
pub mod io;
pub mod net;
pub mod relabel;
pub mod selector;
pub mod standardize;
pub mod train;
pub mod window;

pub use analysis::{RoutingAnalysis, TraceEpisode, analyze_routing, episodes_from_trace};
pub use collect::{
    CollectOptions, LabelledEpisode, RolloutOutcome, RoutingWorker, collect_routing, collect_routing_endpoints,
    collect_routing_with, label_rollouts, split_of,
};
pub use dataset::{
    ROUTING_FORMAT, ROUTING_FORMATS_READ, RoutingMeta, RoutingRow, RoutingSplits, RowSource, Split, ValLayout,
    build_splits, read_routing_dataset, write_routing_dataset,
};
pub use fit::{
    EpochStats, FitConfig, FitReport, SelectorKind, WindowedSplit, fit_selector, predict_split, val_auprc,
};
pub use grid::{
    GridConstraints, GridRow, GridSelection, StabilizerGrid, ValEpisode, pooled_routing_episode, replay_episode,
    score_eta, select_eta,
};
pub use io::{ROUTER_KIND, RouterConfig, load_router, save_router};
pub use net::SelectorNet;
pub use relabel::{
    DeployedRouting, MAX_RELABEL_ROUNDS, RELABEL_SEED_BASE, RELABEL_SEED_SPAN, RelabelOptions, RelabelRollouts,
    Relabelled, RoundMetrics, relabel, relabel_seed,
};
pub use selector::{LearnedSelector, SelectorWeights};
pub use standardize::Standardization;
pub use train::{RouterTrainOptions, TrainedRouter, ValPrediction, train_router};
pub use window::WindowSpec;

/// Everything that can go wrong while fitting, selecting, saving or loading a router. Messages name the file,
/// field or episode that was wrong.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    /// A split holds no decision of a class the selector must learn — e.g. the generalist never reached the
    /// critical phase under privileged routing. The pipeline reports the learned-router rows as not evaluated
    /// on this variant (matched by type, not by message).
    #[error("{split} split has no decision labelled {label}: {consequence}")]
    NoDecisionLabelled {
        /// "training" or "validation".
        split: &'static str,
        /// The missing class ("π_1", "VLA", "with a specialist").
        label: &'static str,
        /// Why that stops the fit.
        consequence: &'static str,
    },
    /// A labelled rollout could not be completed (its env or the runtime failed). Typed so that a caller spreading
    /// episodes over env endpoints can tell a lost endpoint ([`Self::is_env_backend_failure`]) from a fault
    /// that would recur on every endpoint.
    #[error("routing episode {episode} (seed {seed}): {source}")]
    Rollout {
        /// Episode index in the routing dataset.
        episode: u64,
        /// Its reset seed.
        seed: u64,
        /// What failed.
        source: routerlt_core::RolloutError,
    },
    /// Any other bad input or failure, with the file/field it concerns in the message.
    #[error("{0}")]
    Invalid(String),
}

impl RouterError {
    /// Whether this is a rollout whose env backend failed (a remote env's server died or its connection
    /// dropped): the episode can restart from its reset on another endpoint.
    pub fn is_env_backend_failure(&self) -> bool {
        matches!(
            self,
            Self::Rollout { source: routerlt_core::RolloutError::Env(routerlt_core::EnvError::Backend(_)), .. }
        )
    }
}

impl From<std::io::Error> for RouterError {
    fn from(e: std::io::Error) -> Self {
        Self::Invalid(e.to_string())
    }
}

/// `Err(RouterError::Invalid(format!(…)))`.
macro_rules! router_bail {
    ($($arg:tt)*) => { return Err($crate::router::RouterError::Invalid(format!($($arg)*))) };
}
pub(crate) use router_bail;
