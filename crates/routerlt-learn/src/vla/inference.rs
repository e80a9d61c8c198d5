//! A trained generalist at inference ([`Vla`]): checkpoint I/O, the prefix pass and chunk decoding.

use super::config::{ActionHead, StateAttention, VlaConfig};
use super::data::PrefixInput;
use super::model::{VlaModel, time_features};
use super::{KIND, TOKENIZER_FILE};
use crate::checkpoint::{self, CheckpointError};
use crate::tokenizer::Tokenizer;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::path::Path;

/// A trained generalist ready for inference: config, tokenizer and weights on the CPU backend.
#[derive(Debug, Clone)]
pub struct Vla {
    /// Architecture, layout and normalization.
    pub cfg: VlaConfig,
    /// ℓ tokenizer.
    pub tokenizer: Tokenizer,
    /// Weights (inference backend).
    pub model: VlaModel,
}

impl Vla {
    /// Write `dir/{config.json, model.safetensors, tokenizer.json}` atomically.
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        let tok = serde_json::to_vec_pretty(&self.tokenizer)
            .map_err(|e| CheckpointError::Config { path: dir.join(TOKENIZER_FILE), message: e.to_string() })?;
        checkpoint::save(
            dir,
            KIND,
            &self.cfg,
            &checkpoint::module_to_tensors(&self.model),
            &[(TOKENIZER_FILE, tok)],
        )
    }

    /// Load a checkpoint folder written by [`Self::save`] onto the inference `device`; config, tokenizer and every
    /// tensor shape are validated.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, CheckpointError> {
        let ck = checkpoint::load::<VlaConfig>(dir, KIND)?;
        let cfg_path = dir.join(checkpoint::CONFIG_FILE);
        ck.config
            .validate()
            .map_err(|e| CheckpointError::Config { path: cfg_path.clone(), message: e.to_string() })?;
        let tok_path = dir.join(TOKENIZER_FILE);
        let tokenizer: Tokenizer = serde_json::from_slice(&ck.read_extra(TOKENIZER_FILE)?)
            .map_err(|e| CheckpointError::Config { path: tok_path.clone(), message: e.to_string() })?;
        tokenizer
            .validate()
            .map_err(|e| CheckpointError::Config { path: tok_path.clone(), message: e.to_string() })?;
        if tokenizer.vocab_size() != ck.config.vocab_size || tokenizer.max_len() != ck.config.max_lang_tokens {
            return Err(CheckpointError::Config {
                path: tok_path,
                message: format!(
                    "tokenizer has {} words × {} tokens, config.json says vocab_size {} × max_lang_tokens {}",
                    tokenizer.vocab_size(),
                    tokenizer.max_len(),
                    ck.config.vocab_size,
                    ck.config.max_lang_tokens
                ),
            });
        }
        let device = device.clone().without_autodiff();
        let model =
            checkpoint::load_module(VlaModel::skeleton(&ck.config, &device), &ck.tensors, &ck.weights_path)?;
        Ok(Self { cfg: ck.config, tokenizer, model })
    }

    /// Whether the prefix's image and language tokens are blind to q_t ([`StateAttention::Isolated`]).
    pub fn isolates_state(&self) -> bool {
        self.cfg.state_attention == StateAttention::Isolated
    }

    /// Prefix input of one observation (resized frames, tokens, normalized state).
    pub fn prefix_input(&self, frames: &[Vec<u8>], instruction: &str, state: &[f32]) -> PrefixInput {
        let mut p = PrefixInput::default();
        p.push(&self.cfg, frames, &self.tokenizer.encode(instruction), state);
        p
    }

    /// Prefix tokens [B, L, d] of a batch.
    pub fn prefix_tokens(&self, input: &PrefixInput) -> Tensor<3> {
        let (p, l, s) = input.tensors(&self.cfg, &self.model.device());
        self.model.prefix(p, l, s)
    }

    /// Decode the H-step chunk(s) (un-normalized, row-major [B, H, d_a]) from prefix tokens. `noise_seed` seeds
    /// the flow head's initial noise (ignored by regression).
    pub fn decode(&self, prefix: Tensor<3>, noise_seed: u64) -> Vec<f32> {
        let device = prefix.device();
        let [b, _, _] = prefix.dims();
        let (h, da, d) = (self.cfg.horizon, self.cfg.action_dim, self.cfg.d_model);
        let out = match self.cfg.head {
            ActionHead::Regression => self.model.expert(
                prefix,
                Tensor::<3>::zeros([b, h, da], &device),
                Tensor::<2>::zeros([b, d], &device),
            ),
            ActionHead::Flow { steps } => {
                let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
                let eps: Vec<f32> = (0..b * h * da).map(|_| StandardNormal.sample(&mut rng)).collect();
                let mut x = Tensor::<3>::from_data(TensorData::new(eps, [b, h, da]), &device);
                let dt = 1.0 / steps as f32;
                for k in 0..steps {
                    let tau = 1.0 - k as f32 * dt;
                    let time =
                        Tensor::<2>::from_data(TensorData::new(time_features(&vec![tau; b], d), [b, d]), &device);
                    let u = self.model.expert(prefix.clone(), x.clone(), time);
                    x = x - u.mul_scalar(dt);
                }
                x
            }
        };
        let mut v = out.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
        let n = &self.cfg.normalization;
        for (i, a) in v.iter_mut().enumerate() {
            let c = i % da;
            *a = *a * n.action_std[c] + n.action_mean[c];
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vla::tests::tiny_vla;
    use crate::vla::{KEYPOINT_HIDDEN, StemActivation};
    use burn::module::Module;

    #[test]
    fn save_load_round_trip_gives_identical_proposals() {
        let (t, demos) = tiny_vla(ActionHead::Flow { steps: 4 }, 3, 3);
        let dir = tempfile::tempdir().unwrap();
        t.vla.save(&dir.path().join("vla")).unwrap();
        let back = Vla::load(&dir.path().join("vla"), &crate::default_device()).unwrap();
        assert_eq!(back.cfg, t.vla.cfg);
        let f = &demos.episodes[0].frames[0];
        let pi = t.vla.prefix_input(&f.images, &demos.episodes[0].task, &f.state);
        let a = t.vla.decode(t.vla.prefix_tokens(&pi), 5);
        let b = back.decode(back.prefix_tokens(&pi), 5);
        assert_eq!(a, b);
        assert_eq!(a.len(), 4 * 2);
        assert!(a.iter().all(|v| v.is_finite()));
    }

    /// The error of loading a saved tiny generalist whose `config.json` had `from` replaced by `to`.
    fn load_error_after_config_edit(from: &str, to: &str) -> String {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("vla");
        t.vla.save(&p).unwrap();
        let cfg_path = p.join("config.json");
        let text = std::fs::read_to_string(&cfg_path).unwrap();
        let edited = text.replace(from, to);
        assert_ne!(edited, text, "{from:?} is not in the saved config");
        std::fs::write(&cfg_path, edited).unwrap();
        Vla::load(&p, &crate::default_device()).unwrap_err().to_string()
    }

    #[test]
    fn loading_with_mismatched_config_names_the_tensor() {
        let err = load_error_after_config_edit("\"horizon\": 4", "\"horizon\": 5");
        assert!(err.contains("model.safetensors") && err.contains("action_query_emb"), "{err}");
    }

    #[test]
    fn oversized_configs_are_refused_naming_the_field_before_anything_is_allocated() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let d = t.vla.cfg.d_model;
        let err = load_error_after_config_edit(&format!("\"d_model\": {d}"), "\"d_model\": 40000");
        assert!(err.contains("config.json") && err.contains("d_model") && err.contains("maximum"), "{err}");
        let k = t.vla.cfg.keypoints;
        let err = load_error_after_config_edit(&format!("\"keypoints\": {k}"), "\"keypoints\": 100000000");
        assert!(err.contains("keypoints"), "{err}");
        // Every width within bounds, the product not: ≈ 10¹⁰ parameters are refused by the budget, counted on
        // the lazy skeleton (an eager build would need tens of GB and abort this test).
        let mut c = t.vla.cfg.clone();
        (c.d_model, c.d_ff, c.n_heads, c.prefix_layers, c.expert_layers) = (8192, 8192, 8, 16, 16);
        assert!(c.validate().unwrap_err().to_string().contains("parameters"));
    }

    #[test]
    fn a_config_within_bounds_that_disagrees_with_the_weights_fails_on_the_first_tensor_without_allocating_it() {
        // d_model 4096 with 64 + 64 layers is ≈ 10¹⁰ parameters (tens of GB eagerly); the skeleton costs nothing
        // and loading stops at the first tensor whose shape differs.
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut c = t.vla.cfg.clone();
        (c.d_model, c.d_ff, c.prefix_layers, c.expert_layers) = (4096, 4096, 64, 64);
        let skeleton = VlaModel::skeleton(&c, &crate::default_device());
        assert!(skeleton.num_params() > 5_000_000_000);
        let tensors = checkpoint::module_to_tensors(&t.vla.model);
        let err = checkpoint::load_module(skeleton, &tensors, Path::new("x/model.safetensors")).unwrap_err();
        assert!(matches!(err, CheckpointError::ShapeMismatch { .. }), "{err}");
    }

    #[test]
    fn the_keypoint_activation_is_restored_from_the_config_and_used() {
        let (t, demos) = tiny_vla(ActionHead::Regression, 20, 3);
        assert_eq!(t.vla.cfg.keypoint_activation, StemActivation::Relu);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("vla");
        t.vla.save(&p).unwrap();
        let mut back = Vla::load(&p, &crate::default_device()).unwrap();
        assert_eq!(back.model.kp_activation, StemActivation::Relu);
        let f = &demos.episodes[0].frames[0];
        let pi = t.vla.prefix_input(&f.images, &demos.episodes[0].task, &f.state);
        let relu = back.prefix_tokens(&pi).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(relu, t.vla.prefix_tokens(&pi).into_data().try_to_vec::<f32>().unwrap());
        back.model.kp_activation = StemActivation::Gelu;
        let gelu = back.prefix_tokens(&pi).into_data().try_to_vec::<f32>().unwrap();
        assert_ne!(relu, gelu, "the activation must reach the keypoint stem");
    }

    #[test]
    fn a_keypoint_width_that_disagrees_with_the_weights_names_the_stem_tensor() {
        let err = load_error_after_config_edit(
            &format!("\"keypoint_hidden\": {KEYPOINT_HIDDEN}"),
            "\"keypoint_hidden\": 7",
        );
        assert!(err.contains("model.safetensors") && err.contains("kp_"), "{err}");
    }
}
