//! Stage 1: the embedded SmolVLA-shaped generalist π_VLA, trained by behaviour cloning.
//!
//! # Architecture (SmolVLA's shape, sized for 2 CPU cores)
//!
//! ```text
//! camera k (S×S RGB) ─► p×p patches ─► shared patch stem (Linear) ─► + position/camera embedding ─┐
//! ℓ ─► word tokenizer (tokenizer.json) ─► one-hot ─► Linear ─► + position embedding ──────────────┤ prefix
//! q_t ─► normalize ─► Linear ─► one state token ─────────────────────────────────────────────────┘ (L tokens)
//!           │
//!           ▼ transformer encoder (self-attention over the prefix) + LayerNorm  =  prefix tokens  [L, d]
//!           │                                                        (what the RL-token encoder reads)
//!           ▼
//! action expert: H learned action queries (+ noisy actions and time for flow matching), a transformer decoder
//! whose cross-attention reads the prefix tokens ─► Linear ─► ã^VLA_t  (H × d_a, un-normalized)
//! ```
//!
//! The prefix pass ([`VlaModel::prefix`]) and the expert ([`VlaModel::expert`]) are separate calls, so a router
//! decision and a refill on the same observation share one prefix pass: the prefix tokens travel in
//! [`routerlt_core::Encoding::prefix`] and [`EmbeddedGeneralist::propose`] decodes from them.
//!
//! # Action head
//!
//! [`ActionHead::Flow`] is SmolVLA's flow matching (x_τ = τ·ε + (1−τ)·a, the expert predicts u = ε − a, and
//! inference integrates from τ = 1 to 0 with `steps` Euler steps, 10 by default); [`ActionHead::Regression`]
//! predicts the normalized chunk directly with a masked MSE. The default is chosen by measured task success (see
//! the crate README / BENCHMARKS.md for the numbers).
//!
//! # Checkpoint
//!
//! `RUN/vla/` holds `config.json` ([`VlaConfig`], including the state/action normalization statistics),
//! `model.safetensors` and `tokenizer.json` (see [`crate::checkpoint`]).

mod config;
mod dagger;
mod data;
mod generalist;
mod inference;
mod init;
mod model;
mod training;

pub use config::{
    ActionHead, MAX_IMAGE_SIZE, Normalization, Profile, StateAttention, StemActivation, VlaConfig, config_for,
    profile_keypoints, profile_sizes,
};
pub use dagger::{DaggerRollout, dagger_rollout};
pub use data::{DemoEpisode, DemoFrame, DemoSet, PrefixInput, frames_of, horizon_weight, resize_rgb};
pub use generalist::{EmbeddedGeneralist, GeneralistError};
pub use inference::Vla;
pub use init::seeded_init;
pub use model::{KEYPOINT_HIDDEN, VlaModel};
pub use training::{LossPoint, TrainedVla, VlaTrainConfig, eval_loss, train_vla, train_vla_from};

/// Checkpoint kind written into `config.json`.
pub const KIND: &str = "vla";
/// File name of the tokenizer inside a VLA checkpoint folder.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::tokenizer::Tokenizer;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A synthetic demonstration set whose action depends on the image (a bright square's position), the state
    /// and the instruction — so a model that ignores any of the three cannot fit it.
    pub(crate) fn synthetic_demos(episodes: usize, len: usize, size: usize, seed: u64) -> DemoSet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut set = DemoSet::new(vec!["agentview".into(), "wrist".into()], size, 3, 2);
        for e in 0..episodes {
            let task = if e % 2 == 0 { "pick up the butter" } else { "pick up the milk" };
            let sign = if e % 2 == 0 { 1.0 } else { -1.0 };
            let mut frames = Vec::new();
            for _ in 0..len {
                let cx = rng.random_range(0..size);
                let mut img = vec![0u8; size * size * 3];
                for y in 0..size {
                    img[(y * size + cx) * 3] = 255;
                }
                let state: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let action = vec![sign * (cx as f32 / size as f32), state[0] * 0.5];
                frames.push(DemoFrame { images: vec![img.clone(), img], state, action });
            }
            set.push(DemoEpisode { task: task.into(), frames }).unwrap();
        }
        set
    }

    pub(crate) fn tiny_vla(head: ActionHead, steps: usize, seed: u64) -> (TrainedVla, DemoSet) {
        tiny_vla_sharded(head, steps, seed, 1)
    }

    pub(crate) fn tiny_vla_sharded(
        head: ActionHead,
        steps: usize,
        seed: u64,
        grad_shards: usize,
    ) -> (TrainedVla, DemoSet) {
        let demos = synthetic_demos(8, 12, 16, seed);
        let tok = Tokenizer::build(demos.tasks(), None);
        let cfg = config_for(&demos, &tok, Profile::Tiny, head, 4);
        let tc = VlaTrainConfig { steps, batch_size: 16, lr: 3e-3, seed, grad_shards };
        (train_vla(cfg, tok, &demos, None, &tc, &crate::default_device(), |_, _| {}).unwrap(), demos)
    }
}
