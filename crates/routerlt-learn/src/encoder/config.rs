//! The configuration of E_φ ([`EncoderConfig`], stored as `config.json`) and its check against a VLA.

use super::model::RlTokenEncoder;
use crate::vla::Vla;
use crate::{Error, limits};
use burn::module::Module;
use serde::{Deserialize, Serialize};

/// Configuration of E_φ (stored as `config.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// d, the width of the VLA's prefix tokens.
    pub d_prefix: usize,
    /// L, the length of the VLA's prefix.
    pub prefix_len: usize,
    /// Positions of the language tokens inside the prefix (dropped when `image_only`).
    pub lang_start: usize,
    /// Number of language tokens.
    pub lang_len: usize,
    /// The image-only ablation: the encoder does not see the language tokens.
    pub image_only: bool,
    /// Position of the VLA's state token, left out of the encoder's input: set for a generalist whose state token
    /// is isolated ([`StateAttention::Isolated`](crate::vla::StateAttention)), so z_t is computed from the
    /// image–language prefix only. `None` (the serde default): the encoder reads every prefix token.
    #[serde(default)]
    pub state_token: Option<usize>,
    /// d_z, the width of z_t (default 64).
    pub d_z: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Encoder layers.
    pub layers: usize,
    /// Decoder layers (training only).
    pub decoder_layers: usize,
}

impl EncoderConfig {
    /// A default-sized encoder for a VLA.
    pub fn for_vla(vla: &Vla, image_only: bool, d_z: usize) -> Self {
        let r = vla.cfg.lang_range();
        Self {
            d_prefix: vla.cfg.d_model,
            prefix_len: vla.cfg.prefix_len(),
            lang_start: r.start,
            lang_len: r.len(),
            image_only,
            state_token: vla.isolates_state().then(|| vla.cfg.state_index()),
            d_z,
            n_heads: 4,
            d_ff: 2 * d_z,
            layers: 2,
            decoder_layers: 2,
        }
    }

    /// Indices of the prefix tokens the encoder reads, in order.
    pub fn input_indices(&self) -> Vec<usize> {
        (0..self.prefix_len)
            .filter(|&i| !(self.image_only && i >= self.lang_start && i < self.lang_start + self.lang_len))
            .filter(|&i| Some(i) != self.state_token)
            .collect()
    }

    /// Check internal consistency; the message names the offending field.
    pub fn validate(&self) -> Result<(), Error> {
        if self.d_z == 0 || self.n_heads == 0 || !self.d_z.is_multiple_of(self.n_heads) {
            return Err(Error::config(
                "d_z",
                format!("`d_z` {} must be a positive multiple of `n_heads` {}", self.d_z, self.n_heads),
            ));
        }
        if self.d_prefix == 0
            || self.prefix_len == 0
            || self.layers == 0
            || self.decoder_layers == 0
            || self.d_ff == 0
        {
            return Err(Error::config(
                "d_prefix",
                "`d_prefix`, `prefix_len`, `layers`, `decoder_layers`, `d_ff` must be ≥ 1",
            ));
        }
        if self.lang_start + self.lang_len > self.prefix_len {
            return Err(Error::config("lang_start", "`lang_start + lang_len` exceeds `prefix_len`"));
        }
        limits::check_at_most(&[
            (self.d_z, limits::MAX_WIDTH, "d_z"),
            (self.d_prefix, limits::MAX_WIDTH, "d_prefix"),
            (self.prefix_len, limits::MAX_WIDTH, "prefix_len"),
            (self.d_ff, limits::MAX_WIDTH, "d_ff"),
            (self.n_heads, limits::MAX_WIDTH, "n_heads"),
            (self.layers, limits::MAX_LAYERS, "layers"),
            (self.decoder_layers, limits::MAX_LAYERS, "decoder_layers"),
        ])?;
        limits::check_param_budget(RlTokenEncoder::skeleton(self, &crate::default_device()).num_params())?;
        Ok(())
    }

    /// Check that a VLA produces the prefix this encoder was trained on.
    pub fn check_vla(&self, vla: &Vla) -> Result<(), Error> {
        let r = vla.cfg.lang_range();
        if vla.cfg.d_model != self.d_prefix
            || vla.cfg.prefix_len() != self.prefix_len
            || r.start != self.lang_start
            || r.len() != self.lang_len
        {
            return Err(Error::Mismatch(format!(
                "encoder expects prefix {}×{} (language at {}..{}), the VLA produces {}×{} (language at {:?})",
                self.prefix_len,
                self.d_prefix,
                self.lang_start,
                self.lang_start + self.lang_len,
                vla.cfg.prefix_len(),
                vla.cfg.d_model,
                r
            )));
        }
        // An encoder that reads an isolated state token would hand q_t to the router again; one that skips a
        // token the VLA does not isolate would read a different prefix than it was trained on.
        let state = vla.isolates_state().then(|| vla.cfg.state_index());
        if self.state_token != state {
            return Err(Error::Mismatch(format!(
                "encoder `state_token` is {:?}, the VLA's state attention ({:?}) needs {state:?}",
                self.state_token, vla.cfg.state_attention
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::setup;

    #[test]
    fn image_only_drops_language_tokens_and_the_isolated_state_token() {
        // The generalist isolates its state token, so the encoder reads neither it nor (image-only) language.
        let (vla, enc, cache) = setup(true, 2);
        assert!(vla.isolates_state());
        assert_eq!(cache.len, vla.cfg.prefix_len() - vla.cfg.max_lang_tokens - 1);
        let idx = enc.cfg.input_indices();
        assert!(idx.iter().all(|i| !vla.cfg.lang_range().contains(i)));
        assert!(!idx.contains(&vla.cfg.state_index()), "the isolated state token is not read");
        assert_eq!(idx.len(), vla.cfg.image_tokens());
    }
}
