//! Seeded parameter initialization, independent of burn's global RNG.
//!
//! burn's initializers draw from one process-wide generator, so two models built on parallel threads (tests,
//! a trainer and an evaluator) would interleave draws and lose bitwise reproducibility. [`seeded_init`] rewrites
//! every float parameter from a ChaCha stream in module-path order instead: the same seed and the same
//! architecture give the same weights, whatever else runs.

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

struct SeededInit {
    path: Vec<String>,
    rng: ChaCha8Rng,
}

impl ModuleMapper for SeededInit {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let shape = param.lazy_shape().to_vec();
        let n: usize = shape.iter().product();
        let name = self.path.last().map(String::as_str).unwrap_or("");
        let values: Vec<f32> = if name == "gamma" {
            vec![1.0; n]
        } else if name == "beta" || name == "bias" {
            vec![0.0; n]
        } else if name.ends_with("_emb") {
            // Learned tokens and position tables: small normal, as ViT/GPT position embeddings.
            let d = Normal::new(0.0f32, 0.02).unwrap_or_else(|_| unreachable!("constant parameters"));
            (0..n).map(|_| d.sample(&mut self.rng)).collect()
        } else {
            // Linear weights are [d_in, d_out]: Kaiming-uniform bound 1/sqrt(fan_in), burn's Linear default.
            let fan_in = shape.first().copied().unwrap_or(1).max(1) as f32;
            let b = 1.0 / fan_in.sqrt();
            (0..n).map(|_| self.rng.random_range(-b..b)).collect()
        };
        let device = param.lazy_device();
        let id = param.id;
        param.transform_for_load(Tensor::<D>::from_data(TensorData::new(values, shape), &device), id)
    }
}

/// Re-initialize every float parameter of `module` from `seed` (LayerNorm γ = 1, β = 0, biases 0, parameters
/// whose name ends in `_emb` ~ N(0, 0.02²), other weights ~ U(±1/√fan_in)).
pub fn seeded_init<M: Module>(module: M, seed: u64) -> M {
    module.map(&mut SeededInit { path: Vec::new(), rng: ChaCha8Rng::seed_from_u64(seed) })
}
