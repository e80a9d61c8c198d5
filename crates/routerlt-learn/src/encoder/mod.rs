//! Stage 2: the RL-token representation encoder E_φ (RLT), z_t = E_φ(prefix tokens of the frozen VLA).
//!
//! As the paper describes it:
//!
//! - a learned token e_rl is appended to the (frozen, detached) prefix tokens of the generalist;
//! - self-attention runs over the augmented sequence (a small transformer encoder of width d_z, after a linear
//!   projection d → d_z of the prefix tokens plus a learned position embedding);
//! - z_t is the hidden state at the appended position (d_z configurable, default 64);
//! - a *parallel* decoder reconstructs every input prefix token from learned per-position queries conditioned on
//!   z_t (z_t is prepended to the queries as one extra token and a transformer runs over [z_t; queries]); the loss
//!   is the MSE against the prefix tokens;
//! - after training the decoder is dropped ([`TrainedEncoder::encoder`] keeps only E_φ) and the encoder is frozen
//!   (it lives on the inference backend, no gradients).
//!
//! `image_only` (the paper's ablation) removes the language tokens from the encoder's input and from the
//! reconstruction target; image and state tokens stay.
//!
//! The baseline every reconstruction error is reported against is the trivial mean-token predictor: the
//! per-position mean of the training prefix tokens ([`mean_token_mse`]).

mod config;
mod data;
mod inference;
mod model;
mod training;

pub use config::EncoderConfig;
pub use data::{PrefixCache, TokenKind, mean_token_mse, prefix_cache};
pub use inference::FrozenEncoder;
pub use model::{RlTokenDecoder, RlTokenEncoder};
pub use training::{EncoderTrainConfig, KindRecon, TrainedEncoder, train_encoder};

/// Checkpoint kind written into `config.json`.
pub const KIND: &str = "encoder";

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::vla::{ActionHead, Vla};

    pub(crate) fn setup(image_only: bool, steps: usize) -> (Vla, TrainedEncoder, PrefixCache) {
        setup_sharded(image_only, steps, 1)
    }

    pub(crate) fn setup_sharded(
        image_only: bool,
        steps: usize,
        grad_shards: usize,
    ) -> (Vla, TrainedEncoder, PrefixCache) {
        setup_weighted(image_only, steps, grad_shards, 1.0)
    }

    pub(crate) fn setup_weighted(
        image_only: bool,
        steps: usize,
        grad_shards: usize,
        keypoint_weight: f32,
    ) -> (Vla, TrainedEncoder, PrefixCache) {
        let (t, demos) = crate::vla::tests::tiny_vla(ActionHead::Regression, 40, 11);
        let cfg = EncoderConfig {
            n_heads: 2,
            d_ff: 32,
            layers: 1,
            decoder_layers: 1,
            ..EncoderConfig::for_vla(&t.vla, image_only, 16)
        };
        let cache = prefix_cache(&t.vla, &cfg, &demos, 96);
        let tc = EncoderTrainConfig { steps, batch_size: 32, lr: 3e-3, seed: 2, grad_shards, keypoint_weight };
        let enc = train_encoder(cfg, &cache, None, &tc, &crate::default_device(), |_, _| {}).unwrap();
        (t.vla, enc, cache)
    }
}
