//! The frozen E_φ at deployment ([`FrozenEncoder`]): checkpoint I/O and z_t from the full prefix.

use super::KIND;
use super::config::EncoderConfig;
use super::model::RlTokenEncoder;
use crate::checkpoint::{self, CheckpointError};
use burn::tensor::{Device, Int, Tensor, TensorData};
use std::path::Path;

/// A frozen RL-token encoder loaded from (or saved to) a checkpoint folder.
#[derive(Debug, Clone)]
pub struct FrozenEncoder {
    /// Config.
    pub cfg: EncoderConfig,
    /// Weights (inference backend).
    pub model: RlTokenEncoder,
    /// Indices of the prefix tokens E_φ reads, as an index tensor.
    keep: Tensor<1, Int>,
}

impl FrozenEncoder {
    /// Wrap trained weights.
    pub fn new(cfg: EncoderConfig, model: RlTokenEncoder) -> Self {
        let keep = cfg.input_indices();
        let keep = Tensor::from_data(
            TensorData::new(keep.iter().map(|&i| i as i64).collect(), [keep.len()]),
            &model.device(),
        );
        Self { cfg, model, keep }
    }

    /// z_t [B, d_z] from the full prefix tokens [B, L, d] (language tokens dropped for `image_only`).
    pub fn encode(&self, prefix: Tensor<3>) -> Tensor<2> {
        self.model.forward(prefix.select(1, self.keep.clone()))
    }

    /// Write `dir/{config.json, model.safetensors}` atomically.
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        checkpoint::save(dir, KIND, &self.cfg, &checkpoint::module_to_tensors(&self.model), &[])
    }

    /// Load and validate a checkpoint folder onto the inference `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, CheckpointError> {
        let ck = checkpoint::load::<EncoderConfig>(dir, KIND)?;
        ck.config.validate().map_err(|e| CheckpointError::Config {
            path: dir.join(checkpoint::CONFIG_FILE),
            message: e.to_string(),
        })?;
        let fresh = RlTokenEncoder::skeleton(&ck.config, &device.clone().without_autodiff());
        let model = checkpoint::load_module(fresh, &ck.tensors, &ck.weights_path)?;
        Ok(Self::new(ck.config, model))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::tests::setup;

    #[test]
    fn save_load_gives_identical_latents_and_checks_the_vla() {
        let (vla, enc, cache) = setup(false, 3);
        let frozen = FrozenEncoder::new(enc.cfg.clone(), enc.encoder);
        let dir = tempfile::tempdir().unwrap();
        frozen.save(&dir.path().join("encoder")).unwrap();
        let back = FrozenEncoder::load(&dir.path().join("encoder"), &crate::default_device()).unwrap();
        assert!(back.cfg.check_vla(&vla).is_ok());
        let device = crate::default_device();
        let x = Tensor::<3>::from_data(
            TensorData::new(cache.data[..cache.len * cache.dim].to_vec(), [1, cache.len, cache.dim]),
            &device,
        );
        let a = frozen.model.forward(x.clone()).into_data();
        let b = back.model.forward(x).into_data();
        assert_eq!(a, b);
        let mut other = back.cfg.clone();
        other.prefix_len += 1;
        assert!(other.check_vla(&vla).is_err());
    }
}
