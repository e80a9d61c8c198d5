//! [`EmbeddedGeneralist`]: the trained VLA plus the frozen RL-token encoder behind core's [`Generalist`].
//!
//! `encode` runs one prefix pass and E_φ and leaves the prefix tokens in [`Encoding::prefix`]; `propose` decodes
//! the H-step chunk from those tokens without recomputing the prefix (it only falls back to a fresh prefix pass
//! when handed an encoding of another observation or one without tokens, and counts that in
//! [`EmbeddedGeneralist::prefix_passes`] so tests can assert the sharing).

use super::{Vla, frames_of};
use crate::checkpoint::CheckpointError;
use crate::encoder::FrozenEncoder;
use burn::tensor::{Device, Tensor, TensorData};
use routerlt_core::{
    ActionChunk, ControllerError, Encoding, Generalist, GeneralistSpec, Observation, PrefixTokens,
};
use std::path::Path;

/// Why an embedded generalist could not be assembled.
#[derive(Debug, thiserror::Error)]
pub enum GeneralistError {
    /// A checkpoint failed to load.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The encoder was trained on another VLA's prefix ([`crate::Error::Mismatch`]); `encoder` is its folder when
    /// it was loaded from one.
    #[error("{}{source}", encoder.as_ref().map(|p| format!("{}: ", p.display())).unwrap_or_default())]
    Mismatch {
        /// The encoder's checkpoint folder, when loaded from disk.
        encoder: Option<std::path::PathBuf>,
        /// What differs.
        source: crate::Error,
    },
}

/// π_VLA + E_φ, both frozen, on the CPU inference backend.
#[derive(Debug, Clone)]
pub struct EmbeddedGeneralist {
    vla: Vla,
    encoder: FrozenEncoder,
    noise_seed: u64,
    prefix_passes: u64,
}

impl EmbeddedGeneralist {
    /// Assemble from loaded parts (checks that the encoder matches the VLA's prefix).
    pub fn new(vla: Vla, encoder: FrozenEncoder) -> Result<Self, GeneralistError> {
        encoder.cfg.check_vla(&vla).map_err(|source| GeneralistError::Mismatch { encoder: None, source })?;
        Ok(Self { vla, encoder, noise_seed: 0x0f10_5eed, prefix_passes: 0 })
    }

    /// Load from checkpoint folders (`RUN/vla`, `RUN/encoder`) onto the inference `device`.
    pub fn load(vla_dir: &Path, encoder_dir: &Path, device: &Device) -> Result<Self, GeneralistError> {
        let vla = Vla::load(vla_dir, device)?;
        let enc = FrozenEncoder::load(encoder_dir, device)?;
        Self::new(vla, enc).map_err(|e| match e {
            GeneralistError::Mismatch { source, .. } => {
                GeneralistError::Mismatch { encoder: Some(encoder_dir.to_path_buf()), source }
            }
            other => other,
        })
    }

    /// Seed of the flow head's initial noise (mixed with the observation's step index, so a rollout is
    /// reproducible). Ignored by the regression head.
    pub fn with_noise_seed(mut self, seed: u64) -> Self {
        self.noise_seed = seed;
        self
    }

    /// The VLA.
    pub fn vla(&self) -> &Vla {
        &self.vla
    }

    /// The frozen encoder.
    pub fn encoder(&self) -> &FrozenEncoder {
        &self.encoder
    }

    /// Number of prefix forwards run so far.
    pub fn prefix_passes(&self) -> u64 {
        self.prefix_passes
    }

    fn prefix_of(&mut self, obs: &Observation) -> Result<Tensor<3>, ControllerError> {
        let cfg = &self.vla.cfg;
        if obs.proprio.len() != cfg.proprio_dim {
            return Err(ControllerError::Shape {
                what: "generalist proprio",
                expected: format!("{} values", cfg.proprio_dim),
                got: obs.proprio.len().to_string(),
            });
        }
        if obs.proprio.iter().any(|v| !v.is_finite()) {
            return Err(ControllerError::NonFinite { what: "generalist proprio" });
        }
        let frames = frames_of(&obs.images, &cfg.cameras, cfg.image_size)
            .map_err(|e| ControllerError::Backend(format!("generalist: {e}")))?;
        let input = self.vla.prefix_input(&frames, &obs.instruction, &obs.proprio);
        self.prefix_passes += 1;
        Ok(self.vla.prefix_tokens(&input))
    }

    /// One prefix pass + E_φ: (prefix tokens [1, L, d], z_t).
    pub fn encode_tensors(&mut self, obs: &Observation) -> Result<(Tensor<3>, Vec<f32>), ControllerError> {
        let prefix = self.prefix_of(obs)?;
        let z = self.encoder.encode(prefix.clone());
        let z = z
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ControllerError::Backend(format!("generalist latent: {e:?}")))?;
        Ok((prefix, z))
    }
}

impl Generalist for EmbeddedGeneralist {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec {
            horizon: self.vla.cfg.horizon,
            action_dim: self.vla.cfg.action_dim,
            latent_dim: self.encoder.cfg.d_z,
        }
    }

    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        let (prefix, z) = self.encode_tensors(obs)?;
        let [_, l, d] = prefix.dims();
        let data = prefix
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ControllerError::Backend(format!("generalist prefix: {e:?}")))?;
        if z.iter().chain(&data).any(|v| !v.is_finite()) {
            return Err(ControllerError::NonFinite { what: "generalist prefix or latent" });
        }
        out.z = z;
        out.prefix = PrefixTokens { len: l, dim: d, data };
        out.t = obs.t;
        Ok(())
    }

    fn propose(
        &mut self,
        obs: &Observation,
        encoding: &Encoding,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        let (l, d, h, da) =
            (self.vla.cfg.prefix_len(), self.vla.cfg.d_model, self.vla.cfg.horizon, self.vla.cfg.action_dim);
        let p = &encoding.prefix;
        let reusable = encoding.t == obs.t && p.len == l && p.dim == d && p.data.len() == l * d;
        let prefix = if reusable {
            Tensor::<3>::from_data(TensorData::new(p.data.clone(), [1, p.len, p.dim]), &self.vla.model.device())
        } else {
            self.prefix_of(obs)?
        };
        let seed = self.noise_seed ^ obs.t.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let chunk = self.vla.decode(prefix, seed);
        if chunk.len() != h * da {
            return Err(ControllerError::Shape {
                what: "generalist proposal",
                expected: format!("{h} × {da} values"),
                got: chunk.len().to_string(),
            });
        }
        if chunk.iter().any(|v| !v.is_finite()) {
            return Err(ControllerError::NonFinite { what: "generalist proposal" });
        }
        *out = ActionChunk::new(da, chunk).ok_or_else(|| ControllerError::Shape {
            what: "generalist proposal",
            expected: format!("a multiple of {da} values"),
            got: "another length".into(),
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::{EncoderConfig, EncoderTrainConfig, FrozenEncoder, prefix_cache, train_encoder};
    use crate::vla::ActionHead;
    use routerlt_core::Image;

    fn generalist() -> (EmbeddedGeneralist, Observation) {
        generalist_with(crate::vla::StateAttention::Isolated)
    }

    /// A tiny trained generalist whose prefix uses `attention` (the encoder built to match it).
    fn generalist_with(attention: crate::vla::StateAttention) -> (EmbeddedGeneralist, Observation) {
        let (mut t, demos) = crate::vla::tests::tiny_vla(ActionHead::Flow { steps: 2 }, 3, 5);
        (t.vla.cfg.state_attention, t.vla.model.state_attention) = (attention, attention);
        let cfg = EncoderConfig {
            n_heads: 2,
            d_ff: 16,
            layers: 1,
            decoder_layers: 1,
            ..EncoderConfig::for_vla(&t.vla, false, 8)
        };
        let cache = prefix_cache(&t.vla, &cfg, &demos, 16);
        let e = train_encoder(
            cfg,
            &cache,
            None,
            &EncoderTrainConfig {
                steps: 2,
                batch_size: 4,
                lr: 1e-3,
                seed: 1,
                grad_shards: 1,
                keypoint_weight: 1.0,
            },
            &crate::default_device(),
            |_, _| {},
        )
        .unwrap();
        let g = EmbeddedGeneralist::new(t.vla, FrozenEncoder::new(e.cfg, e.encoder)).unwrap();
        // A 24×24 camera frame: resized to the model's 16×16 on the way in.
        let obs = Observation {
            t: 3,
            images: ["agentview", "wrist"].iter().map(|n| Image::black(*n, 24, 24)).collect(),
            proprio: vec![0.1, 0.2, 0.3],
            instruction: "pick up the butter".into(),
        };
        (g, obs)
    }

    #[test]
    fn encode_then_propose_costs_one_prefix_pass() {
        let (mut g, obs) = generalist();
        let mut enc = Encoding::default();
        g.encode(&obs, &mut enc).unwrap();
        assert_eq!(enc.z.len(), 8);
        let mut chunk = ActionChunk::empty(2);
        g.propose(&obs, &enc, &mut chunk).unwrap();
        assert_eq!(g.prefix_passes(), 1);
        assert_eq!(chunk.len(), g.spec().horizon);
        // Same observation + encoding → same chunk (the flow noise is seeded by t).
        let mut again = ActionChunk::empty(2);
        g.propose(&obs, &enc, &mut again).unwrap();
        assert_eq!(chunk, again);
        // A stale encoding (another step) is not reused.
        let later = Observation { t: 4, ..obs.clone() };
        g.propose(&later, &enc, &mut again).unwrap();
        assert_eq!(g.prefix_passes(), 2);
    }

    /// z_t of `g` on `obs` with q_t shifted by `dq`, as bits.
    fn z_bits(g: &mut EmbeddedGeneralist, obs: &Observation, dq: f32) -> Vec<u32> {
        let o = Observation { proprio: obs.proprio.iter().map(|v| v + dq).collect(), ..obs.clone() };
        g.encode_tensors(&o).unwrap().1.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn z_t_of_an_isolated_generalist_is_bitwise_blind_to_proprioception() {
        let (mut g, obs) = generalist();
        assert!(g.vla().isolates_state() && g.encoder().cfg.state_token == Some(g.vla().cfg.state_index()));
        for dq in [0.37, -2.0, 10.0] {
            assert_eq!(z_bits(&mut g, &obs, 0.0), z_bits(&mut g, &obs, dq), "dq = {dq}");
        }
        // The action chunk still reads q_t (through the state token, which attends to everything).
        let chunk = |g: &mut EmbeddedGeneralist, dq: f32| {
            let o = Observation { proprio: obs.proprio.iter().map(|v| v + dq).collect(), ..obs.clone() };
            let mut enc = Encoding::default();
            g.encode(&o, &mut enc).unwrap();
            let mut c = ActionChunk::empty(2);
            g.propose(&o, &enc, &mut c).unwrap();
            c
        };
        assert_ne!(chunk(&mut g, 0.0), chunk(&mut g, 10.0));
        // With full attention (and an encoder reading every token) the same shift moves z_t.
        let (mut full, obs) = generalist_with(crate::vla::StateAttention::Full);
        assert_eq!(full.encoder().cfg.state_token, None);
        assert_ne!(z_bits(&mut full, &obs, 0.0), z_bits(&mut full, &obs, 10.0));
    }

    #[test]
    fn an_encoder_that_reads_an_isolated_state_token_is_refused() {
        let (g, _) = generalist();
        let mut cfg = g.encoder().cfg.clone();
        cfg.state_token = None;
        let err = cfg.check_vla(g.vla()).unwrap_err();
        assert!(matches!(&err, crate::Error::Mismatch(m) if m.contains("state_token")), "{err}");
    }

    #[test]
    fn bad_observations_are_errors_not_panics() {
        let (mut g, obs) = generalist();
        let mut enc = Encoding::default();
        let bad = Observation { proprio: vec![0.0], ..obs.clone() };
        assert!(g.encode(&bad, &mut enc).is_err());
        let bad = Observation { images: vec![Image::black("agentview", 8, 8)], ..obs.clone() };
        assert!(g.encode(&bad, &mut enc).unwrap_err().to_string().contains("cameras"));
        let mut im = Image::black("agentview", 8, 8);
        im.rgb.truncate(5);
        let bad = Observation { images: vec![im, Image::black("wrist", 8, 8)], ..obs };
        assert!(g.encode(&bad, &mut enc).is_err());
    }

    #[test]
    fn load_rejects_an_encoder_of_another_vla() {
        let (g, _) = generalist();
        let dir = tempfile::tempdir().unwrap();
        g.vla().save(&dir.path().join("vla")).unwrap();
        let mut cfg = g.encoder().cfg.clone();
        cfg.prefix_len += 2;
        let enc = crate::encoder::RlTokenEncoder::new(&cfg, 0, &crate::default_device());
        FrozenEncoder::new(cfg, enc).save(&dir.path().join("encoder")).unwrap();
        let err = EmbeddedGeneralist::load(
            &dir.path().join("vla"),
            &dir.path().join("encoder"),
            &crate::default_device(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("encoder"), "{err}");
    }
}
