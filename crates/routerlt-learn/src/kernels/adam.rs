//! Adam with the moment and parameter updates as one pass over each parameter (issue 24's "the optimizer's moment
//! updates in place").
//!
//! Why: burn's `Adam` composes a step from thirteen tensor ops (m₁ β₁, g (1 − β₁), their sum, m₂ β₂, g², its
//! scaling, the m₂ sum, m₁ c, √m₂, + ε′, the division, the learning-rate product, the subtraction), each a pass
//! over the parameter and most an allocation. Every trainer here steps every parameter every update, so on the specialist's
//! small networks those passes were a visible share of the update (BENCHMARKS.md §5.7).
//!
//! Why the floats are burn's, bitwise: per element the pass computes the very f32 operations of burn-optim's
//! `AdaptiveMomentum::transform` and `Adam::step`, in their order — m₁ ← m₁ β₁ + g (1 − β₁),
//! m₂ ← m₂ β₂ + (g g)(1 − β₂), p ← p − ((m₁ c) / (√m₂ + ε √(1 − β₂ᵗ))) lr with c = √(1 − β₂ᵗ) / (1 − β₁ᵗ) — and IEEE
//! addition, multiplication, division and square root are exactly rounded on every instruction set (Rust never
//! contracts them into an FMA). So the default build uses it too: a run's numbers do not move, which
//! `tests::fused_steps_are_burns_bitwise` checks step by step against burn's own `Adam`, grad clipping included.
//! The first step (no moments yet) and any input it does not cover (another dtype, AMSGrad) are burn's own step.
//!
//! The state is burn's `AdamState`, so optimizer records — `--resume` checkpoints included — load either way.

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, DType, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::grad_clipping::GradientClippingConfig;
use burn::optim::{Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::tensor::{Bytes, Device, Tensor};

use super::math;

/// β₁ of every Adam here (burn's default).
pub const BETA_1: f32 = 0.9;
/// β₂ of every Adam here (burn's default).
pub const BETA_2: f32 = 0.999;

/// The per-step scalars of one Adam step at step t, each computed in f32 exactly as burn computes it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamCoefficients {
    /// β₁
    pub beta_1: f32,
    /// 1 − β₁
    pub one_minus_beta_1: f32,
    /// β₂
    pub beta_2: f32,
    /// 1 − β₂
    pub one_minus_beta_2: f32,
    /// c = √(1 − β₂ᵗ) / (1 − β₁ᵗ)
    pub correction: f32,
    /// ε √(1 − β₂ᵗ), the denominator's shift
    pub epsilon: f32,
    /// lr, rounded to f32 as burn's `mul_scalar` rounds it
    pub lr: f32,
}

impl AdamCoefficients {
    /// The coefficients of step `time` (1-based: the step that makes the state's time `time`).
    pub fn at(beta_1: f32, beta_2: f32, epsilon: f32, time: usize, lr: LearningRate) -> Self {
        let t = time.min(i32::MAX as usize) as i32;
        let bias_correction2_sqrt = (1.0 - beta_2.powi(t)).sqrt();
        Self {
            beta_1,
            one_minus_beta_1: 1.0 - beta_1,
            beta_2,
            one_minus_beta_2: 1.0 - beta_2,
            correction: bias_correction2_sqrt / (1.0 - beta_1.powi(t)),
            epsilon: epsilon * bias_correction2_sqrt,
            lr: lr as f32,
        }
    }
}

/// One Adam step over contiguous slices of equal length: `param`, `m1` and `m2` are updated in place.
pub fn adam_step(param: &mut [f32], grad: &[f32], m1: &mut [f32], m2: &mut [f32], c: AdamCoefficients) {
    math::run(
        math::Isa::Best,
        #[inline(always)]
        || adam_pass(param, grad, m1, m2, c),
    )
}

#[inline(always)]
fn adam_pass(param: &mut [f32], grad: &[f32], m1: &mut [f32], m2: &mut [f32], c: AdamCoefficients) {
    for (((p, &g), a), b) in param.iter_mut().zip(grad).zip(m1.iter_mut()).zip(m2.iter_mut()) {
        *a = *a * c.beta_1 + g * c.one_minus_beta_1;
        *b = *b * c.beta_2 + (g * g) * c.one_minus_beta_2;
        *p -= (*a * c.correction) / (b.sqrt() + c.epsilon) * c.lr;
    }
}

/// The fused step as a backend op (flex only: the one backend the workspace builds).
#[backend_extension(Flex)]
pub trait FusedAdamOps: Backend {
    /// One Adam step of a parameter from its gradient and moments: (parameter, m₁, m₂) after the step.
    fn fused_adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        coefficients: AdamCoefficients,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// `t` itself when it owns its storage and spans all of it contiguously (so the step can write into it), else a
/// contiguous copy.
fn owned_f32(t: FlexTensor) -> FlexTensor {
    let whole = t.layout().contiguous_offsets() == Some((0, t.shape().num_elements()))
        && t.bytes().len() == t.shape().num_elements() * std::mem::size_of::<f32>();
    if t.is_unique() && whole {
        return t;
    }
    let values = t.to_contiguous().as_slice::<f32>().map(<[f32]>::to_vec).unwrap_or_default();
    FlexTensor::new(Bytes::from_elems(values), Layout::contiguous(t.shape()), DType::F32)
}

impl FusedAdamOps for Flex {
    fn fused_adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        c: AdamCoefficients,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let all_f32 = [&param, &grad, &moment_1, &moment_2].iter().all(|t| t.dtype() == DType::F32);
        let same_shape = [&grad, &moment_1, &moment_2].iter().all(|t| t.shape() == param.shape());
        if !(all_f32 && same_shape) {
            return composed(param, grad, moment_1, moment_2, c);
        }
        let grad = grad.to_contiguous();
        let (mut param, mut m1, mut m2) = (owned_f32(param), owned_f32(moment_1), owned_f32(moment_2));
        // `owned_f32` returns tensors this call owns alone, so every slice is there; should one not be (a weak
        // reference `is_unique` does not count, say), nothing has been written yet and the composed step runs.
        if let (Some(g), Some(p), Some(a), Some(b)) = (
            grad.as_slice::<f32>(),
            param.try_storage_mut::<f32>(),
            m1.try_storage_mut::<f32>(),
            m2.try_storage_mut::<f32>(),
        ) {
            adam_step(p, g, a, b, c);
            return (param, m1, m2);
        }
        composed(param, grad, m1, m2, c)
    }
}

/// The same step from flex's own ops (another dtype, or mismatched shapes, which then fail as burn's would).
fn composed(
    param: FlexTensor,
    grad: FlexTensor,
    m1: FlexTensor,
    m2: FlexTensor,
    c: AdamCoefficients,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let m1 = Flex::float_add(
        Flex::float_mul_scalar(m1, c.beta_1.into()),
        Flex::float_mul_scalar(grad.clone(), c.one_minus_beta_1.into()),
    );
    let m2 = Flex::float_add(
        Flex::float_mul_scalar(m2, c.beta_2.into()),
        Flex::float_mul_scalar(Flex::float_mul(grad.clone(), grad), c.one_minus_beta_2.into()),
    );
    let update = Flex::float_div(
        Flex::float_mul_scalar(m1.clone(), c.correction.into()),
        Flex::float_add_scalar(Flex::float_sqrt(m2.clone()), c.epsilon.into()),
    );
    (Flex::float_sub(param, Flex::float_mul_scalar(update, c.lr.into())), m1, m2)
}

/// Adam (β₁ = 0.9, β₂ = 0.999, no weight decay, no AMSGrad) whose steps after the first are one fused pass.
#[derive(Clone)]
pub struct FusedAdam {
    epsilon: f32,
    /// burn's own Adam with the same settings: the first step and the inputs the fused pass does not cover.
    reference: Adam,
}

impl FusedAdam {
    /// Adam with ε = `epsilon`.
    pub fn new(epsilon: f32) -> Self {
        let reference = AdamConfig::new().with_beta_1(BETA_1).with_beta_2(BETA_2).with_epsilon(epsilon).build();
        Self { epsilon, reference }
    }
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        // The first step starts the moments from g (burn writes g (1 − β₁), not 0 · β₁ + g (1 − β₁), which
        // differs in the sign of a zero), so it stays burn's; it runs once per parameter.
        let Some(AdamState { momentum }) = state else { return self.reference.step(lr, tensor, grad, None) };
        let covered = momentum.max_moment_2.is_none()
            && [tensor.dtype(), grad.dtype(), momentum.moment_1.dtype(), momentum.moment_2.dtype()]
                .iter()
                .all(|d| *d == burn::tensor::DType::F32);
        if !covered {
            return self.reference.step(lr, tensor, grad, Some(AdamState::new(momentum)));
        }
        let time = momentum.time + 1;
        let c = AdamCoefficients::at(BETA_1, BETA_2, self.epsilon, time, lr);
        let (p, m1, m2) = <Dispatch as FusedAdamOps>::fused_adam_step(
            tensor.into_dispatch(),
            grad.into_dispatch(),
            momentum.moment_1.into_dispatch(),
            momentum.moment_2.into_dispatch(),
            c,
        );
        let momentum = AdaptiveMomentumState::new(time, Tensor::from_dispatch(m1), Tensor::from_dispatch(m2));
        (Tensor::from_dispatch(p), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

/// The module optimizer every trainer uses: [`FusedAdam`] with ε = `epsilon`, and `grad_clipping` applied to
/// each parameter's gradient before its step (as `AdamConfig::with_grad_clipping(..).init()` does).
pub fn adam(epsilon: f32, grad_clipping: Option<GradientClippingConfig>) -> ModuleOptimizer {
    let optim = ModuleOptimizer::from(FusedAdam::new(epsilon));
    match grad_clipping {
        Some(config) => optim.with_grad_clipping(config.init()),
        None => optim,
    }
}

/// burn's default ε for Adam (what `AdamConfig::new()` uses).
pub const DEFAULT_EPSILON: f32 = 1e-5;

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
    use burn::optim::GradientsParams;
    use burn::tensor::TensorData;

    #[derive(Module, Debug)]
    struct Net {
        a: Linear,
        norm: LayerNorm,
        b: Linear,
    }

    impl Net {
        fn new(device: &Device) -> Self {
            Self {
                a: LinearConfig::new(6, 16).init(device),
                norm: LayerNormConfig::new(16).init(device),
                b: LinearConfig::new(16, 3).init(device),
            }
        }
        fn forward(&self, x: Tensor<2>) -> Tensor<2> {
            self.b.forward(burn::tensor::activation::relu(self.norm.forward(self.a.forward(x))))
        }
    }

    fn batch(step: usize, device: &Device) -> Tensor<2> {
        let v: Vec<f32> =
            (0..8 * 6).map(|i| (((i * 7919 + step * 104_729) % 2003) as f32 / 1001.5) - 1.0).collect();
        Tensor::from_data(TensorData::new(v, [8, 6]), device)
    }

    fn weights(net: &Net) -> Vec<u32> {
        let mut out = Vec::new();
        for t in [net.a.weight.val(), net.b.weight.val()] {
            out.extend(t.into_data().try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()));
        }
        for t in [net.a.bias.as_ref(), net.b.bias.as_ref(), Some(&net.norm.gamma)].into_iter().flatten() {
            out.extend(t.val().into_data().try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()));
        }
        out
    }

    /// `steps` Adam steps of `net` under `optim`, the weights' bits after each.
    fn train(mut net: Net, mut optim: ModuleOptimizer, steps: usize, lr: f64) -> Vec<Vec<u32>> {
        let device = crate::default_device().autodiff();
        let mut trace = Vec::new();
        for step in 0..steps {
            let loss = net.forward(batch(step, &device)).square().mean();
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(lr, net, grads);
            trace.push(weights(&net));
        }
        trace
    }

    #[test]
    fn fused_steps_are_burns_bitwise() {
        // One initial network for both optimizers (burn's initializers draw from a global generator).
        let start = Net::new(&crate::default_device().autodiff());
        for (eps, clip, lr) in [
            (1e-8, None, 3e-4),
            (DEFAULT_EPSILON, Some(GradientClippingConfig::Norm(1.0)), 2e-3),
            (DEFAULT_EPSILON, None, 0.1),
        ] {
            let burn = {
                let mut c = AdamConfig::new().with_epsilon(eps);
                if let Some(g) = &clip {
                    c = c.with_grad_clipping(Some(g.clone()));
                }
                train(start.clone(), c.init(), 40, lr)
            };
            let ours = train(start.clone(), adam(eps, clip.clone()), 40, lr);
            assert_eq!(burn.len(), ours.len());
            for (step, (b, o)) in burn.iter().zip(&ours).enumerate() {
                assert!(b == o, "ε {eps}, clip {clip:?}, lr {lr}: weights differ after step {}", step + 1);
            }
            // The weights moved: a comparison of two frozen networks would pass for any optimizer.
            assert_ne!(ours[0], ours[39]);
        }
    }

    #[test]
    fn the_slice_pass_is_the_composed_step() {
        let n = 37;
        let g: Vec<f32> = (0..n).map(|i| ((i * 31 % 17) as f32 - 8.0) / 3.0).collect();
        let (mut p, mut m1, mut m2): (Vec<f32>, Vec<f32>, Vec<f32>) = (
            (0..n).map(|i| i as f32 / 10.0 - 1.5).collect(),
            (0..n).map(|i| (i as f32 - 18.0) / 100.0).collect(),
            (0..n).map(|i| i as f32 / 1000.0).collect(),
        );
        let c = AdamCoefficients::at(BETA_1, BETA_2, 1e-8, 5, 1e-3);
        let shape =
            |v: &[f32]| FlexTensor::new(Bytes::from_elems(v.to_vec()), Layout::contiguous([n].into()), DType::F32);
        let (cp, c1, c2) = composed(shape(&p), shape(&g), shape(&m1), shape(&m2), c);
        adam_step(&mut p, &g, &mut m1, &mut m2, c);
        for (ours, theirs) in [(&p, cp), (&m1, c1), (&m2, c2)] {
            let theirs = theirs.as_slice::<f32>().unwrap().to_vec();
            assert_eq!(
                ours.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                theirs.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }

    #[test]
    fn a_sole_parameter_is_written_in_place() {
        // The point of the pass: no new buffer for the parameter or its moments when nothing else holds them.
        let n = 5;
        let t = |v: f32| FlexTensor::new(Bytes::from_elems(vec![v; n]), Layout::contiguous([n].into()), DType::F32);
        let (p, m1, m2) = (t(1.0), t(0.1), t(0.2));
        let ptrs = [&p, &m1, &m2].map(|x| x.as_slice::<f32>().unwrap().as_ptr());
        let c = AdamCoefficients::at(BETA_1, BETA_2, 1e-8, 3, 0.1);
        let (p, m1, m2) = Flex::fused_adam_step(p, t(0.5), m1, m2, c);
        assert_eq!([&p, &m1, &m2].map(|x| x.as_slice::<f32>().unwrap().as_ptr()), ptrs);
        assert!(p.as_slice::<f32>().unwrap().iter().all(|v| *v < 1.0));
    }

    #[test]
    fn a_shared_parameter_is_copied_not_written() {
        // The learner's target critic can share a parameter's storage: the step must leave the other owner as it was.
        let n = 5;
        let t = FlexTensor::new(Bytes::from_elems(vec![1.0f32; n]), Layout::contiguous([n].into()), DType::F32);
        let other = t.clone();
        let z = || FlexTensor::new(Bytes::from_elems(vec![0.5f32; n]), Layout::contiguous([n].into()), DType::F32);
        let (p, _, _) = Flex::fused_adam_step(t, z(), z(), z(), AdamCoefficients::at(BETA_1, BETA_2, 1e-8, 3, 0.1));
        assert_eq!(other.as_slice::<f32>().unwrap(), &[1.0f32; 5][..]);
        assert!(p.as_slice::<f32>().unwrap().iter().all(|v| *v < 1.0));
    }
}
