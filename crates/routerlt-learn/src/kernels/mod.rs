//! Fused softmax and GELU with their own backward under autodiff (issue 24's lever for the generalist step).
//!
//! Why: under autodiff burn composes softmax from five tracked ops (max, sub, exp, sum, div), each a pass over the
//! tensor, an allocation and a tape node, and its `exp` backward computes `exp` a second time; its GELU forward and
//! backward call libm's scalar `erff`. In the generalist's BC step those were the largest elementwise costs
//! (BENCHMARKS.md §5.7). Here each is one op: a forward kernel and a backward kernel ([`math`]), vectorized, the
//! softmax's backward reading the saved output (dx = y ⊙ (g − Σ g ⊙ y)), GELU's the saved input.
//!
//! The ops go through burn's backend-extension mechanism: [`FusedOps`] is implemented for the flex backend (the
//! kernels) and for `Autodiff<Flex>` (the kernels plus a tape node whose backward is the fused backward), and
//! burn's `Dispatch` routes a tensor to the one matching its device. Models call [`softmax`] and [`gelu`] here
//! only where [`FUSED`] says so: the default build keeps burn's own ops, so that its numbers stay those published.

pub mod adam;
pub mod math;
pub mod transformer;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::ops::{ActivationOps, FloatTensorOps, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, DType, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::LayerNorm;
use burn::tensor::{Bytes, Tensor};

/// Whether the models use the fused ops: on in the `fast-kernels` build, off in the default build (whose floats
/// every published number was measured with).
pub const FUSED: bool = cfg!(feature = "fast-kernels");

/// The fused ops, per backend.
#[backend_extension(Flex, Autodiff)]
pub trait FusedOps: Backend {
    /// Softmax along `dim`.
    fn fused_softmax(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self>;
    /// Softmax's backward along `dim` from its output `y` and the output's gradient `g`.
    fn fused_softmax_backward(y: FloatTensor<Self>, g: FloatTensor<Self>, dim: usize) -> FloatTensor<Self>;
    /// GELU, erf form.
    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// GELU's backward from its input `x` and the output's gradient `g`.
    fn fused_gelu_backward(x: FloatTensor<Self>, g: FloatTensor<Self>) -> FloatTensor<Self>;
    /// LayerNorm over the last axis with scale `gamma` and shift `beta` (both `[d]`).
    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self>;
}

/// Softmax along `dim` as one fused op.
pub fn softmax<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_softmax(x.into_dispatch(), dim))
}

/// GELU (erf form) as one fused op.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_gelu(x.into_dispatch()))
}

/// ε of every LayerNorm in the models. The fused op needs it passed because a `LayerNorm` keeps its ε private, so
/// every model builds its LayerNorms with this constant (`with_epsilon`, `with_layer_norm_eps`); it is burn's
/// default, so the default build's floats are those of before. `model_layer_norm_uses_each_models_epsilon` holds
/// the fused op to the models' own modules.
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// LayerNorm as one fused op. A LayerNorm without a shift, or an input that is not f32 (burn's forward widens
/// f16 to f32 for the sums), falls back to burn's.
pub fn layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let Some(beta) = &ln.beta else { return ln.forward(x) };
    if x.dtype() != burn::tensor::DType::F32 {
        return ln.forward(x);
    }
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_layer_norm(
        x.into_dispatch(),
        ln.gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        LAYER_NORM_EPS,
    ))
}

/// The LayerNorm the models use: the fused op when [`FUSED`], burn's otherwise.
pub fn model_layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    if FUSED { layer_norm(ln, x) } else { ln.forward(x) }
}

/// The softmax the models use: the fused op when [`FUSED`], burn's otherwise.
pub fn model_softmax<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    if FUSED { softmax(x, dim) } else { burn::tensor::activation::softmax(x, dim) }
}

/// The GELU the models use: the fused op when [`FUSED`], burn's otherwise.
pub fn model_gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if FUSED { gelu(x) } else { burn::tensor::activation::gelu(x) }
}

/// `(n, inner)` of `shape` around axis `dim` (the slice kernels read `[outer, n, inner]` row-major).
fn around(shape: &[usize], dim: usize) -> (usize, usize) {
    (shape[dim], shape[dim + 1..].iter().product())
}

/// A contiguous f32 tensor of `shape` from `data`.
fn flex_f32(data: Vec<f32>, shape: burn::tensor::Shape) -> FlexTensor {
    FlexTensor::new(Bytes::from_elems(data), Layout::contiguous(shape), DType::F32)
}

/// The f32 elements of `t`, contiguous (a copy only when `t` is a strided view), or `None` for another dtype.
fn contiguous_f32(t: &FlexTensor) -> Option<FlexTensor> {
    (t.dtype() == DType::F32).then(|| t.to_contiguous())
}

/// The elements of a contiguous f32 tensor (empty for any other).
fn f32s(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().unwrap_or_default()
}

/// The fused LayerNorm's forward on flex: (y, x̂, 1/√(σ² + ε) per row), or `None` unless all three are f32.
fn flex_layer_norm(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    epsilon: f64,
) -> Option<(FlexTensor, FlexTensor, FlexTensor)> {
    let (x, gamma, beta) = (contiguous_f32(x)?, contiguous_f32(gamma)?, contiguous_f32(beta)?);
    let shape = x.shape();
    let (xs, gs, bs) = (x.as_slice::<f32>()?, gamma.as_slice::<f32>()?, beta.as_slice::<f32>()?);
    let d = gs.len();
    if d == 0 || bs.len() != d || shape.last() != Some(&d) {
        return None;
    }
    let rows = xs.len() / d;
    let (mut y, mut xhat, mut rstd) = (vec![0.0f32; xs.len()], vec![0.0f32; xs.len()], vec![0.0f32; rows]);
    math::layer_norm(xs, gs, bs, epsilon as f32, &mut y, &mut xhat, &mut rstd);
    Some((flex_f32(y, shape.clone()), flex_f32(xhat, shape), flex_f32(rstd, [rows].into())))
}

impl FusedOps for Flex {
    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        match flex_layer_norm(&x, &gamma, &beta, epsilon) {
            Some((y, _, _)) => y,
            None => <Flex as ModuleOps<Flex>>::layer_norm(x, gamma, Some(beta), epsilon),
        }
    }

    fn fused_softmax(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        let Some(c) = contiguous_f32(&x) else { return <Flex as ActivationOps<Flex>>::softmax(x, dim) };
        let shape = c.shape();
        let (n, inner) = around(&shape, dim);
        let src = c.as_slice::<f32>().unwrap_or_else(|| unreachable!("a contiguous f32 tensor"));
        let mut out = vec![0.0f32; src.len()];
        math::softmax(src, &mut out, n, inner);
        flex_f32(out, shape)
    }

    fn fused_softmax_backward(y: FloatTensor<Self>, g: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        let (Some(yc), Some(gc)) = (contiguous_f32(&y), contiguous_f32(&g)) else {
            // Another dtype's forward fell back to burn's softmax; its backward is composed the same way.
            let dot = Flex::float_sum_dim(Flex::float_mul(g.clone(), y.clone()), dim);
            return Flex::float_mul(y, Flex::float_sub(g, dot));
        };
        let (y, g) = (yc, gc);
        let shape = y.shape();
        let (n, inner) = around(&shape, dim);
        let (ys, gs) = (y.as_slice::<f32>().unwrap_or_default(), g.as_slice::<f32>().unwrap_or_default());
        let mut out = vec![0.0f32; ys.len()];
        math::softmax_backward(ys, gs, &mut out, n, inner);
        flex_f32(out, shape)
    }

    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let Some(c) = contiguous_f32(&x) else { return <Flex as ActivationOps<Flex>>::gelu(x) };
        let src = c.as_slice::<f32>().unwrap_or_else(|| unreachable!("a contiguous f32 tensor"));
        let mut out = vec![0.0f32; src.len()];
        math::gelu(src, &mut out);
        flex_f32(out, c.shape())
    }

    fn fused_gelu_backward(x: FloatTensor<Self>, g: FloatTensor<Self>) -> FloatTensor<Self> {
        let (Some(x), Some(g)) = (contiguous_f32(&x), contiguous_f32(&g)) else {
            return <Flex as ActivationOps<Flex>>::gelu_backward(x, g);
        };
        let (xs, gs) = (x.as_slice::<f32>().unwrap_or_default(), g.as_slice::<f32>().unwrap_or_default());
        let mut out = vec![0.0f32; xs.len()];
        math::gelu_backward(xs, gs, &mut out);
        flex_f32(out, x.shape())
    }
}

/// The softmax's tape node: its state is the forward's output and the axis.
#[derive(Debug)]
struct SoftmaxBackward;

impl<B: Backend + FusedOps> Backward<B, 1> for SoftmaxBackward {
    type State = (FloatTensor<B>, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (y, dim) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |g| B::fused_softmax_backward(y, g, dim));
    }
}

/// GELU's tape node: its state is the forward's input.
#[derive(Debug)]
struct GeluBackward;

impl<B: Backend + FusedOps> Backward<B, 1> for GeluBackward {
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let x = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |g| B::fused_gelu_backward(x, g));
    }
}

/// LayerNorm's tape node over (x, γ, β): its state is x̂, 1/√(σ² + ε) per row, and γ.
#[derive(Debug)]
struct LayerNormBackward;

impl Backward<Flex, 3> for LayerNormBackward {
    type State = (FlexTensor, FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        let (xhat, rstd, gamma) = ops.state;
        let g = contiguous_f32(&g).unwrap_or_else(|| unreachable!("the gradient of an f32 output is f32"));
        let (gs, hs, rs, gm) = (f32s(&g), f32s(&xhat), f32s(&rstd), f32s(&gamma));
        let d = gm.len();
        let (mut dx, mut dgamma, mut dbeta) = (vec![0.0f32; gs.len()], vec![0.0f32; d], vec![0.0f32; d]);
        math::layer_norm_backward(gs, hs, rs, gm, &mut dx, &mut dgamma, &mut dbeta);
        let [px, pg, pb] = ops.parents;
        if let Some(node) = px {
            grads.register::<Flex>(node.id, flex_f32(dx, xhat.shape()));
        }
        if let Some(node) = pg {
            grads.register::<Flex>(node.id, flex_f32(dgamma, [d].into()));
        }
        if let Some(node) = pb {
            grads.register::<Flex>(node.id, flex_f32(dbeta, [d].into()));
        }
    }
}

// Concrete over flex (the one backend the workspace builds) so that the LayerNorm's forward can hand its x̂ and
// 1/√(σ² + ε) straight to its tape node.
impl<C: CheckpointStrategy> FusedOps for Autodiff<Flex, C> {
    fn fused_softmax(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        // Compute-bound: the backward reads the saved output instead of recomputing the forward.
        match SoftmaxBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let y = Flex::fused_softmax(x.into_primitive(), dim);
                prep.finish((y.clone(), dim), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(Flex::fused_softmax(x.into_primitive(), dim)),
        }
    }

    fn fused_softmax_backward(y: FloatTensor<Self>, g: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        // Never on the tape (the tape calls the inner backend's); composed so that a second derivative exists.
        let dot = Self::float_sum_dim(Self::float_mul(g.clone(), y.clone()), dim);
        Self::float_mul(y, Self::float_sub(g, dot))
    }

    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match GeluBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let input = x.into_primitive();
                let y = Flex::fused_gelu(input.clone());
                prep.finish(input, y)
            }
            OpsKind::UnTracked(prep) => prep.finish(Flex::fused_gelu(x.into_primitive())),
        }
    }

    fn fused_gelu_backward(x: FloatTensor<Self>, g: FloatTensor<Self>) -> FloatTensor<Self> {
        // Never on the tape either; composed as the erf form's derivative g (Φ(x) + x φ(x)). (burn's default
        // `gelu_backward` is the tanh approximation's.)
        let cdf = Self::float_mul_scalar(
            Self::float_add_scalar(
                Self::float_erf(Self::float_mul_scalar(x.clone(), std::f64::consts::FRAC_1_SQRT_2.into())),
                1.0.into(),
            ),
            0.5.into(),
        );
        let gauss = Self::float_exp(Self::float_mul_scalar(Self::float_mul(x.clone(), x.clone()), (-0.5).into()));
        let pdf = Self::float_mul_scalar(gauss, (1.0 / (2.0 * std::f64::consts::PI).sqrt()).into());
        Self::float_mul(g, Self::float_add(cdf, Self::float_mul(x, pdf)))
    }

    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        let Some((y, xhat, rstd)) = flex_layer_norm(x.primitive(), gamma.primitive(), beta.primitive(), epsilon)
        else {
            return <Self as ModuleOps<Self>>::layer_norm(x, gamma, Some(beta), epsilon);
        };
        match LayerNormBackward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let gamma = contiguous_f32(gamma.primitive()).unwrap_or_else(|| unreachable!("checked f32 above"));
                prep.finish((xhat, rstd, gamma), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LayerNormConfig;
    use burn::tensor::TensorData;

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= tol * scale, "{what}: {x} vs {y}");
        }
    }

    fn input(shape: [usize; 3], seed: usize, scale: f32, device: &burn::tensor::Device) -> Tensor<3> {
        let n = shape.iter().product::<usize>();
        let v: Vec<f32> = (0..n).map(|i| scale * ((((i + seed) * 7919) % 1999) as f32 / 999.5 - 1.0)).collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// The fused op and burn's, forward and the input's gradient under a weighted sum, on one input.
    fn same_as_burn(fused: impl Fn(Tensor<3>) -> Tensor<3>, burn: impl Fn(Tensor<3>) -> Tensor<3>, x: Tensor<3>) {
        let (xa, xb) = (x.clone().require_grad(), x.require_grad());
        let (ya, yb) = (fused(xa.clone()), burn(xb.clone()));
        let w = input(ya.dims(), 3, 1.0, &ya.device());
        assert_close(&values(ya.clone()), &values(yb.clone()), 1e-5, "forward");
        let (ga, gb) = ((ya * w.clone()).sum().backward(), (yb * w).sum().backward());
        assert_close(&values(xa.grad(&ga).unwrap()), &values(xb.grad(&gb).unwrap()), 1e-4, "input gradient");
    }

    #[test]
    fn softmax_matches_burn_on_every_axis() {
        let device = crate::default_device().autodiff();
        for dim in 0..3 {
            same_as_burn(
                |x| softmax(x, dim),
                |x| burn::tensor::activation::softmax(x, dim),
                input([4, 9, 8], 1, 4.0, &device),
            );
        }
        // A strided view (a transpose) is read in its logical order.
        same_as_burn(
            |x| softmax(x.swap_dims(1, 2), 2),
            |x| burn::tensor::activation::softmax(x.swap_dims(1, 2), 2),
            input([2, 5, 6], 2, 3.0, &device),
        );
    }

    #[test]
    fn gelu_matches_burn() {
        let device = crate::default_device().autodiff();
        same_as_burn(gelu, burn::tensor::activation::gelu, input([3, 7, 33], 4, 5.0, &device));
    }

    #[test]
    fn layer_norm_matches_burn_with_parameter_gradients() {
        let device = crate::default_device().autodiff();
        let mut ln = LayerNormConfig::new(24).init(&device);
        // Non-trivial γ and β, so that their gradients and their use in dx are both checked.
        ln.gamma = burn::module::Param::from_tensor(input([1, 1, 24], 5, 1.0, &device).reshape([24]) + 1.5);
        ln.beta = Some(burn::module::Param::from_tensor(input([1, 1, 24], 6, 0.5, &device).reshape([24])));
        same_as_burn(|x| layer_norm(&ln, x), |x| ln.forward(x), input([3, 5, 24], 7, 2.0, &device));
        let x = input([3, 5, 24], 8, 2.0, &device);
        let w = input([3, 5, 24], 9, 1.0, &device);
        let ga = (layer_norm(&ln, x.clone()) * w.clone()).sum().backward();
        let gb = (ln.forward(x) * w).sum().backward();
        let grad =
            |g: &burn::tensor::Gradients, p: &burn::module::Param<Tensor<1>>| values(p.val().grad(g).unwrap());
        assert_close(&grad(&ga, &ln.gamma), &grad(&gb, &ln.gamma), 1e-4, "dγ");
        let beta = ln.beta.as_ref().unwrap();
        assert_close(&grad(&ga, beta), &grad(&gb, beta), 1e-4, "dβ");
    }

    #[test]
    fn model_layer_norm_uses_each_models_epsilon() {
        // Every LayerNorm the models build: the generalist's prefix and expert layers and its final norm, the
        // RL-token encoder's and decoder's, and a specialist critic's. On rows whose variance (≈ 3 × 10⁻⁷) is below
        // ε, a wrong ε moves the output by a factor, not a rounding.
        use crate::encoder::{EncoderConfig, RlTokenDecoder, RlTokenEncoder};
        use rand::SeedableRng;
        let device = crate::default_device();
        let (t, _) = crate::vla::tests::tiny_vla(crate::vla::ActionHead::Regression, 1, 3);
        let vla = &t.vla.model;
        let enc_cfg = EncoderConfig::for_vla(&t.vla, false, 16);
        let (enc, dec) = (RlTokenEncoder::new(&enc_cfg, 1, &device), RlTokenDecoder::new(&enc_cfg, 1, &device));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let critic = crate::specialist::nets::Mlp::new(8, &[16, 16], 1, true, &mut rng, &device);
        let mut norms = vec![vla.prefix_norm.clone(), enc.norm.clone()];
        for l in vla.prefix_tf.layers.iter().chain(&enc.tf.layers).chain(&dec.tf.layers) {
            norms.extend([l.norm_1.clone(), l.norm_2.clone()]);
        }
        for l in &vla.expert_tf.layers {
            norms.extend([l.norm_1.clone(), l.norm_2.clone(), l.norm_3.clone()]);
        }
        norms.extend(critic.norms.iter().cloned());
        assert!(norms.len() >= 10);
        for ln in &norms {
            let [d] = ln.gamma.dims();
            let x = input([2, 3, d], 10, 1e-3, &device);
            assert_close(&values(layer_norm(ln, x.clone())), &values(ln.forward(x)), 1e-4, "ε");
        }
    }

    #[test]
    fn without_autodiff_the_flex_kernels_run_directly() {
        let device = crate::default_device();
        let x = input([2, 4, 10], 11, 3.0, &device);
        let s = values(softmax(x.clone(), 2));
        assert_close(&s, &values(burn::tensor::activation::softmax(x.clone(), 2)), 1e-5, "softmax");
        assert_close(&values(gelu(x.clone())), &values(burn::tensor::activation::gelu(x)), 1e-5, "gelu");
    }
}
