//! The pluggable parts of Algorithm 1: the generalist, the specialists and the phase selector.
//!
//! Implementations live outside this crate (the burn models in `routerlt-learn`, a gRPC client in
//! `routerlt-bridge`, scripted controllers in tests); the [`crate::Runtime`] only sees these traits.

use crate::{ActionChunk, Observation, StepInfo};
use std::fmt;

/// Prefix tokens of the generalist: `len × dim` hidden states (the VLM's final-normed prefix output).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PrefixTokens {
    /// Number of tokens L.
    pub len: usize,
    /// Token width d.
    pub dim: usize,
    /// `len * dim` values, row-major.
    pub data: Vec<f32>,
}

/// The output of one prefix pass: z_t plus whatever the generalist needs to decode a proposal without
/// recomputing the prefix.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Encoding {
    /// z_t ∈ ℝ^{d_z}, the RL-token state.
    pub z: Vec<f32>,
    /// The prefix tokens the action expert attends to (may be empty for generalists that cache internally).
    pub prefix: PrefixTokens,
    /// Control step of the observation this encoding was computed from.
    pub t: u64,
}

/// Static shape of a generalist.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GeneralistSpec {
    /// H, the proposal horizon.
    pub horizon: usize,
    /// d_a.
    pub action_dim: usize,
    /// d_z.
    pub latent_dim: usize,
}

/// A failed controller call. The runtime turns it into a recorded fault; it never reaches the actuator.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ControllerError {
    /// An input or output of the wrong shape: `what` (e.g. "specialist z / q") is `got` where `expected` was
    /// expected (both as the controller states them, e.g. "≥ 5 rows × 7").
    Shape {
        /// Which input or output.
        what: &'static str,
        /// The shape the controller takes.
        expected: String,
        /// The shape it was given.
        got: String,
    },
    /// A NaN or infinite value in `what` (an input, or what the controller computed).
    NonFinite {
        /// Which input or output.
        what: &'static str,
    },
    /// The controller's own machinery failed (a tensor conversion, a frame that does not decode).
    Backend(String),
    /// A call to a remote controller (`call`: "encode", "propose") failed or missed its deadline.
    Remote {
        /// Which call.
        call: &'static str,
        /// The transport's or the server's message.
        message: String,
    },
}

impl fmt::Display for ControllerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Shape { what, expected, got } => write!(f, "{what}: expected {expected}, got {got}"),
            Self::NonFinite { what } => write!(f, "{what} is not finite"),
            Self::Backend(m) => f.write_str(m),
            Self::Remote { call, message } => write!(f, "remote generalist {call} failed: {message}"),
        }
    }
}

impl std::error::Error for ControllerError {}

/// The frozen generalist π_VLA together with the frozen RL-token encoder E_φ.
///
/// One prefix pass ([`Generalist::encode`]) yields z_t; [`Generalist::propose`] decodes the H-step proposal
/// ã^VLA_t from that same pass, so a router decision and a refill on one observation cost one prefix forward.
pub trait Generalist {
    /// H, d_a, d_z.
    fn spec(&self) -> GeneralistSpec;
    /// Start of an episode: reseed any sampling (e.g. flow-matching noise) so the same seed replays bitwise.
    fn reset(&mut self, _seed: u64) {}
    /// Prefix pass + RL token: write z_t (and the prefix) for `obs` into `out`.
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError>;
    /// Decode the H-step proposal from an encoding of the same observation into `out`.
    fn propose(
        &mut self,
        obs: &Observation,
        encoding: &Encoding,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError>;
}

/// An RL specialist π_k: (z_t, q_t, ã_t) ↦ â^k_t, a C-step chunk.
pub trait Specialist {
    /// C, the specialist's chunk length.
    fn chunk_len(&self) -> usize;
    /// Start of an episode: reseed any sampling so the same seed replays bitwise.
    fn reset(&mut self, _seed: u64) {}
    /// Write â^k_t (C rows) into `out`. `reference` is ã_t (C rows of the VLA proposal).
    fn act(
        &mut self,
        z: &[f32],
        proprio: &[f32],
        reference: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError>;
}

/// What a phase selector may read at a router decision.
#[derive(Clone, Copy, Debug)]
pub struct SelectorInput<'a> {
    /// Z_t = [z_{t-(W-1)Δ}; …; z_t], oldest first, `w * d_z` values.
    pub window: &'a [f32],
    /// W.
    pub w: usize,
    /// d_z.
    pub d_z: usize,
    /// The current observation (a learned selector ignores it: z_t is its sole input).
    pub observation: &'a Observation,
    /// Privileged info of the current observation. Only oracle selectors read it; deploy-time selectors must not.
    pub privileged: Option<&'a StepInfo>,
}

/// f_φ: turns the window into the posterior p_t over 𝒞 (index 0 = VLA, k = π_k).
pub trait PhaseSelector {
    /// |𝒞| = M + 1.
    fn num_controllers(&self) -> usize;
    /// Start of an episode (a selector with internal state clears it).
    fn reset(&mut self) {}
    /// Write p_t (|𝒞| values summing to 1) into `out`. Non-finite values are tolerated by the runtime: they count
    /// as a below-exit decision for every specialist.
    fn posterior(&mut self, input: &SelectorInput<'_>, out: &mut [f32]);
}
