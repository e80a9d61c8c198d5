//! Chunk-level replay for the RL specialists: the transitions, the window construction that turns executed
//! steps into them ([`window`]), the buffers and the mini-batches the learner trains on.
//!
//! A transition is anchored at step t and covers the next L ≤ C *executed* actions (DESIGN §4); the learner's
//! target is `Σ_{i<L} γ^i r_{t+i} + γ^L (1 − done) min_j Q̄_j(s_{t+L}, π(s_{t+L}))`.

pub mod buffer;
pub mod window;

pub use buffer::{Batch, ReplayBuffer, ReplayError, Source, Transition, chunk_return, sample_mixed};
pub use window::{ChunkWindower, StepRecord, WindowConfig};
