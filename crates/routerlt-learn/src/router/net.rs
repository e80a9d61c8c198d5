//! f_φ as a burn module: the differentiable twin of [`super::LearnedSelector`].
//!
//! Z_t (W latents) → shared Linear(d_z → hidden) + ReLU at every position (one weight matrix, tied across
//! positions) → concatenation (W · hidden) → Linear → one logit (binary) or |𝒞| logits (multi).

use super::SelectorWeights;
use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::relu;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The phase-selector network.
#[derive(Module, Debug)]
pub struct SelectorNet {
    /// The shared projection Linear(d_z → hidden), applied to every window position.
    pub proj: Linear,
    /// The head Linear(W · hidden → outputs).
    pub head: Linear,
}

fn linear_from(weight: &[f32], bias: &[f32], d_in: usize, d_out: usize, device: &Device) -> Linear {
    Linear {
        weight: Param::from_tensor(Tensor::from_data(TensorData::new(weight.to_vec(), [d_in, d_out]), device)),
        bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(bias.to_vec(), [d_out]), device))),
    }
}

fn tensor_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default()
}

impl SelectorNet {
    /// PyTorch's default Linear initialization (U(±1/√fan_in) for weight and bias), drawn from a seeded ChaCha
    /// stream so a fit is bitwise reproducible regardless of burn's global RNG.
    pub fn init(d_z: usize, w: usize, hidden: usize, outputs: usize, rng: &mut ChaCha8Rng) -> SelectorWeights {
        let mut uniform = |n: usize, fan_in: usize| -> Vec<f32> {
            let bound = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        SelectorWeights {
            d_z,
            w,
            hidden,
            outputs,
            proj_weight: uniform(d_z * hidden, d_z),
            proj_bias: uniform(hidden, d_z),
            head_weight: uniform(w * hidden * outputs, w * hidden),
            head_bias: uniform(outputs, w * hidden),
        }
    }

    /// Build the module from φ on `device` (an autodiff device for training).
    pub fn from_weights(weights: &SelectorWeights, device: &Device) -> Self {
        let (d, h, o) = (weights.d_z, weights.hidden, weights.outputs);
        Self {
            proj: linear_from(&weights.proj_weight, &weights.proj_bias, d, h, device),
            head: linear_from(&weights.head_weight, &weights.head_bias, weights.w * h, o, device),
        }
    }

    /// Read φ back out of the module.
    pub fn to_weights(&self, d_z: usize, w: usize) -> SelectorWeights {
        let [_, hidden] = self.proj.weight.val().dims();
        let [_, outputs] = self.head.weight.val().dims();
        let bias = |b: &Option<Param<Tensor<1>>>| b.as_ref().map(|p| tensor_values(p.val())).unwrap_or_default();
        SelectorWeights {
            d_z,
            w,
            hidden,
            outputs,
            proj_weight: tensor_values(self.proj.weight.val()),
            proj_bias: bias(&self.proj.bias),
            head_weight: tensor_values(self.head.weight.val()),
            head_bias: bias(&self.head.bias),
        }
    }

    /// Logits for a batch of standardized windows `[B, W, d_z]` → `[B, outputs]`.
    pub fn forward(&self, windows: Tensor<3>) -> Tensor<2> {
        let [b, w, d] = windows.dims();
        let hidden = relu(self.proj.forward(windows.reshape([b * w, d])));
        let [_, h] = hidden.dims();
        self.head.forward(hidden.reshape([b, w * h]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::router::{LearnedSelector, Standardization};
    use rand::SeedableRng;

    #[test]
    fn weights_round_trip_through_the_module() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let w = SelectorNet::init(5, 2, 4, 3, &mut rng);
        let net = SelectorNet::from_weights(&w, &crate::default_device());
        assert_eq!(net.to_weights(5, 2), w);
    }

    #[test]
    fn burn_forward_equals_plain_forward() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (d, w, h) = (7, 2, 64);
        for outputs in [1, 3] {
            let weights = SelectorNet::init(d, w, h, outputs, &mut rng);
            let net = SelectorNet::from_weights(&weights, &crate::default_device());
            let mut plain = LearnedSelector::new(weights, Standardization::identity(d)).unwrap();
            let batch = 4;
            let x: Vec<f32> = (0..batch * w * d).map(|_| rng.random_range(-2.0..2.0)).collect();
            let out = tensor_values(
                net.forward(Tensor::from_data(TensorData::new(x.clone(), [batch, w, d]), &crate::default_device())),
            );
            for (i, win) in x.chunks_exact(w * d).enumerate() {
                let l = plain.logits(win);
                for (k, v) in l.iter().enumerate() {
                    assert!(
                        (v - out[i * outputs + k]).abs() < 1e-5,
                        "row {i} logit {k}: {v} vs {}",
                        out[i * outputs + k]
                    );
                }
            }
        }
    }
}
