//! The specialist's networks: the Gaussian actor π_k(· | z, q, ã) and the twin critics Q_1, Q_2(z, q, â).
//!
//! Both work in *normalised* action units (each component mapped from [low, high] to [−1, 1]) so the fixed σ,
//! the deviation penalty and the critic inputs mean the same thing for every action dimension.

use super::config::SpecialistConfig;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// A ReLU MLP, optionally with LayerNorm after every hidden layer (the critics use it, as in Q-chunking/RLPD).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    pub(crate) norms: Vec<LayerNorm>,
}

impl Mlp {
    /// `input → hidden… → output`, weights U(−1/√fan_in, 1/√fan_in) from `rng` (so the initialisation is
    /// seeded without touching the backend's global RNG).
    pub fn new(
        input: usize,
        hidden: &[usize],
        output: usize,
        layer_norm: bool,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        dims.push(output);
        let mut layers = Vec::with_capacity(dims.len() - 1);
        for w in dims.windows(2) {
            let (fan_in, fan_out) = (w[0], w[1]);
            let k = 1.0 / (fan_in as f32).sqrt();
            let weight: Vec<f32> = (0..fan_in * fan_out).map(|_| rng.random_range(-k..k)).collect();
            let bias: Vec<f32> = (0..fan_out).map(|_| rng.random_range(-k..k)).collect();
            layers.push(Linear {
                weight: Param::from_tensor(Tensor::from_data(TensorData::new(weight, [fan_in, fan_out]), device)),
                bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(bias, [fan_out]), device))),
            });
        }
        let norms = if layer_norm {
            hidden
                .iter()
                .map(|&h| LayerNormConfig::new(h).with_epsilon(crate::kernels::LAYER_NORM_EPS).init(device))
                .collect()
        } else {
            Vec::new()
        };
        Self { layers, norms }
    }

    /// The same architecture with uninitialized (lazy) parameters, to load a checkpoint into: its tensors are
    /// checked against these shapes before anything config-sized is allocated.
    pub fn skeleton(input: usize, hidden: &[usize], output: usize, layer_norm: bool, device: &Device) -> Self {
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        dims.push(output);
        let layers = dims.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect();
        let norms = if layer_norm {
            hidden
                .iter()
                .map(|&h| LayerNormConfig::new(h).with_epsilon(crate::kernels::LAYER_NORM_EPS).init(device))
                .collect()
        } else {
            Vec::new()
        };
        Self { layers, norms }
    }

    /// Forward pass, `[B, input] → [B, output]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(h);
            if i < last {
                if let Some(norm) = self.norms.get(i) {
                    h = crate::kernels::model_layer_norm(norm, h);
                }
                h = relu(h);
            }
        }
        h
    }
}

/// π_k: the mean μ(z, q, ã) ∈ [−1, 1]^{C·d_a} of a diagonal Gaussian with fixed σ.
#[derive(Module, Debug)]
pub struct Actor {
    mlp: Mlp,
}

impl Actor {
    /// The device the parameters live on (lazy parameters included, without initializing them).
    pub fn device(&self) -> Device {
        // An MLP has at least its output layer.
        self.mlp.layers[0].weight.lazy_device()
    }

    /// An actor for `cfg`.
    pub fn new(cfg: &SpecialistConfig, rng: &mut ChaCha8Rng, device: &Device) -> Self {
        let input = cfg.state_dim() + cfg.chunk_dim();
        Self { mlp: Mlp::new(input, &cfg.actor_hidden, cfg.chunk_dim(), false, rng, device) }
    }

    /// The actor of `cfg` with lazy parameters (see [`Mlp::skeleton`]).
    pub fn skeleton(cfg: &SpecialistConfig, device: &Device) -> Self {
        let input = cfg.state_dim() + cfg.chunk_dim();
        Self { mlp: Mlp::skeleton(input, &cfg.actor_hidden, cfg.chunk_dim(), false, device) }
    }

    /// μ for states `[B, d_s]` and (possibly zeroed) references `[B, C·d_a]`, normalised units: the direct actor
    /// `tanh(f(s, m ⊙ ã))`, or with `residual = Some(b)` the residual actor `clamp(ã + b·tanh(f(s, m ⊙ ã)))`,
    /// whose base is the true reference `base` (the dropout only hides it from the network's input).
    pub fn mean(&self, state: Tensor<2>, reference: Tensor<2>, residual: Option<(f32, Tensor<2>)>) -> Tensor<2> {
        let h = tanh(self.mlp.forward(Tensor::cat(vec![state, reference], 1)));
        match residual {
            None => h,
            Some((b, base)) => base.add(h.mul_scalar(b)).clamp(-1.0, 1.0),
        }
    }
}

/// Twin critics Q_1, Q_2 on s = (z, q) and the flattened chunk. The critics do not see the reference.
#[derive(Module, Debug)]
pub struct TwinCritic {
    q1: Mlp,
    q2: Mlp,
}

impl TwinCritic {
    /// Two independently initialised critics for `cfg`.
    pub fn new(cfg: &SpecialistConfig, rng: &mut ChaCha8Rng, device: &Device) -> Self {
        let input = cfg.state_dim() + cfg.chunk_dim();
        Self {
            q1: Mlp::new(input, &cfg.critic_hidden, 1, true, rng, device),
            q2: Mlp::new(input, &cfg.critic_hidden, 1, true, rng, device),
        }
    }

    /// The critics of `cfg` with lazy parameters (see [`Mlp::skeleton`]).
    pub fn skeleton(cfg: &SpecialistConfig, device: &Device) -> Self {
        let input = cfg.state_dim() + cfg.chunk_dim();
        Self {
            q1: Mlp::skeleton(input, &cfg.critic_hidden, 1, true, device),
            q2: Mlp::skeleton(input, &cfg.critic_hidden, 1, true, device),
        }
    }

    /// (Q_1, Q_2), each `[B, 1]`.
    pub fn forward(&self, state: Tensor<2>, chunk: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let x = Tensor::cat(vec![state, chunk], 1);
        (self.q1.forward(x.clone()), self.q2.forward(x))
    }

    /// Q_1 alone (the actor maximises it).
    pub fn q1(&self, state: Tensor<2>, chunk: Tensor<2>) -> Tensor<2> {
        self.q1.forward(Tensor::cat(vec![state, chunk], 1))
    }
}

/// Collects every float parameter of a module, flattened, in visiting order.
struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}

/// θ̄ ← (1 − τ) θ̄ + τ θ, parameter by parameter in visiting order.
struct Polyak {
    source: std::vec::IntoIter<Tensor<1>>,
    tau: f32,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(src) = self.source.next() else { return param };
        let tau = self.tau;
        param.map(|t| {
            let shape = t.shape();
            t.mul_scalar(1.0 - tau).add(src.reshape(shape).mul_scalar(tau))
        })
    }
}

/// Polyak-average `target` towards `online` (same architecture; `online` must be on `target`'s device, e.g. a
/// [`Module::valid`] snapshot).
pub fn polyak_update<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut collect = Collect(Vec::new());
    online.visit(&mut collect);
    target.map(&mut Polyak { source: collect.0.into_iter(), tau })
}
