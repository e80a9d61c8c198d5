//! The forward pass of burn's `TransformerEncoder` and `TransformerDecoder` with the fused softmax, GELU and
//! LayerNorm.
//!
//! Why a second forward and not other modules: the parameters stay burn's modules, so checkpoints, the
//! parameter count and initialization are untouched, and only the three ops change. Each function mirrors burn-nn
//! 0.22's forward line for line (pre- or post-norm, residuals, dropout, masks filled with the attention's
//! `min_float`); the tests hold the outputs and every parameter gradient to burn's own.

use burn::nn::Linear;
use burn::nn::activation::Activation;
use burn::nn::attention::MultiHeadAttention;
use burn::nn::transformer::{
    PositionWiseFeedForward, TransformerDecoder, TransformerDecoderInput, TransformerDecoderLayer,
    TransformerEncoder, TransformerEncoderInput, TransformerEncoderLayer,
};
use burn::tensor::{Bool, Tensor};

use super::{FUSED, gelu, layer_norm, softmax};

/// The encoder pass the models run: [`encoder_forward`] when [`FUSED`], burn's own forward otherwise.
pub fn encoder(encoder: &TransformerEncoder, x: Tensor<3>, mask_attn: Option<Tensor<3, Bool>>) -> Tensor<3> {
    if FUSED {
        return encoder_forward(encoder, x, mask_attn.as_ref());
    }
    let mut input = TransformerEncoderInput::new(x);
    if let Some(mask) = mask_attn {
        input = input.mask_attn(mask);
    }
    encoder.forward(input)
}

/// The decoder pass the models run: [`decoder_forward`] when [`FUSED`], burn's own forward otherwise.
pub fn decoder(decoder: &TransformerDecoder, target: Tensor<3>, memory: Tensor<3>) -> Tensor<3> {
    if FUSED {
        decoder_forward(decoder, target, &memory)
    } else {
        decoder.forward(TransformerDecoderInput::new(target, memory))
    }
}

/// `encoder.forward(TransformerEncoderInput::new(x).mask_attn(mask))`, with the fused ops.
pub fn encoder_forward(
    encoder: &TransformerEncoder,
    mut x: Tensor<3>,
    mask_attn: Option<&Tensor<3, Bool>>,
) -> Tensor<3> {
    for layer in &encoder.layers {
        x = encoder_layer(layer, x, mask_attn);
    }
    x
}

fn encoder_layer(layer: &TransformerEncoderLayer, x: Tensor<3>, mask_attn: Option<&Tensor<3, Bool>>) -> Tensor<3> {
    let residual = if layer.norm_first { layer_norm(&layer.norm_2, x.clone()) } else { x.clone() };
    let residual = attention(&layer.mha, residual.clone(), residual, mask_attn);
    let mut x = x + layer.dropout.forward(residual);
    let residual = if layer.norm_first {
        layer_norm(&layer.norm_1, x.clone())
    } else {
        x = layer_norm(&layer.norm_1, x);
        x.clone()
    };
    let mut x = x + layer.dropout.forward(feed_forward(&layer.pwff, residual));
    if !layer.norm_first {
        x = layer_norm(&layer.norm_2, x);
    }
    x
}

/// `decoder.forward(TransformerDecoderInput::new(target, memory))` (no masks), with the fused ops.
pub fn decoder_forward(decoder: &TransformerDecoder, mut target: Tensor<3>, memory: &Tensor<3>) -> Tensor<3> {
    for layer in &decoder.layers {
        target = decoder_layer(layer, target, memory);
    }
    target
}

fn decoder_layer(layer: &TransformerDecoderLayer, x: Tensor<3>, memory: &Tensor<3>) -> Tensor<3> {
    let residual = if layer.norm_first { layer_norm(&layer.norm_3, x.clone()) } else { x.clone() };
    let residual = attention(&layer.self_attn, residual.clone(), residual, None);
    let mut x = x + layer.dropout.forward(residual);
    let residual = if layer.norm_first {
        layer_norm(&layer.norm_1, x.clone())
    } else {
        x = layer_norm(&layer.norm_1, x);
        x.clone()
    };
    let residual = attention(&layer.cross_attn, residual, memory.clone(), None);
    let mut x = x + layer.dropout.forward(residual);
    let residual = if layer.norm_first {
        layer_norm(&layer.norm_2, x.clone())
    } else {
        x = layer_norm(&layer.norm_2, x);
        x.clone()
    };
    let mut x = x + layer.dropout.forward(feed_forward(&layer.pwff, residual));
    if !layer.norm_first {
        x = layer_norm(&layer.norm_3, x);
    }
    x
}

/// Multi-head attention's context (queries from `query`, keys and values from `memory`).
fn attention(
    mha: &MultiHeadAttention,
    query: Tensor<3>,
    memory: Tensor<3>,
    mask_attn: Option<&Tensor<3, Bool>>,
) -> Tensor<3> {
    let [b, s1, d] = query.dims();
    let heads = |x: Tensor<3>, linear: &Linear| {
        let [b, s, _] = x.dims();
        linear.forward(x).reshape([b, s, mha.n_heads, mha.d_k]).swap_dims(1, 2)
    };
    let q = heads(query, &mha.query);
    let k = heads(memory.clone(), &mha.key);
    let v = heads(memory, &mha.value);
    let mut scores = q.matmul(k.transpose()).div_scalar((mha.d_k as f32).sqrt());
    if let Some(mask) = mask_attn {
        let [mb, m1, m2] = mask.dims();
        scores = scores.mask_fill(mask.clone().reshape([mb, 1, m1, m2]), mha.min_float);
    }
    let weights =
        if mha.quiet_softmax { burn::tensor::activation::quiet_softmax(scores, 3) } else { softmax(scores, 3) };
    let weights = mha.dropout.forward(weights);
    let context = weights.matmul(v).swap_dims(1, 2).reshape([b, s1, d]);
    mha.output.forward(context)
}

fn feed_forward(pwff: &PositionWiseFeedForward, x: Tensor<3>) -> Tensor<3> {
    let h = pwff.linear_inner.forward(x);
    let h = match &pwff.activation {
        Activation::Gelu(g) if !g.approximate => gelu(h),
        other => other.forward(h),
    };
    pwff.linear_outer.forward(pwff.dropout.forward(h))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::transformer::{TransformerDecoderConfig, TransformerEncoderConfig};
    use burn::tensor::TensorData;

    fn close(a: Tensor<3>, b: Tensor<3>, tol: f32) {
        let (a, b) = (a.into_data().try_to_vec::<f32>().unwrap(), b.into_data().try_to_vec::<f32>().unwrap());
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= tol * y.abs().max(1.0), "{x} vs {y}");
        }
    }

    /// Every parameter gradient of `module`, and the gradients of `inputs`, from two losses, compared; returns how
    /// many parameters had one.
    fn grads_close<M: Module>(module: &M, inputs: &[&Tensor<3>], la: Tensor<1>, lb: Tensor<1>, tol: f32) -> usize {
        let (ga, gb) = (la.backward(), lb.backward());
        for x in inputs {
            let (a, b) = (x.grad(&ga).expect("fused input gradient"), x.grad(&gb).expect("burn input gradient"));
            close(a, b, tol);
        }
        let mut compared = 0;
        let mut visit = GradCompare { ga: &ga, gb: &gb, tol, compared: &mut compared };
        module.visit(&mut visit);
        compared
    }

    struct GradCompare<'a> {
        ga: &'a burn::tensor::Gradients,
        gb: &'a burn::tensor::Gradients,
        tol: f32,
        compared: &'a mut usize,
    }

    impl burn::module::ModuleVisitor for GradCompare<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let t = param.val();
            let (a, b) = match (t.grad(self.ga), t.grad(self.gb)) {
                (Some(a), Some(b)) => (a, b),
                (None, None) => return,
                (a, b) => panic!("a gradient on one side only (fused: {}, burn: {})", a.is_some(), b.is_some()),
            };
            let (a, b) = (a.into_data().try_to_vec::<f32>().unwrap(), b.into_data().try_to_vec::<f32>().unwrap());
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
            for (x, y) in a.iter().zip(&b) {
                // The floor: a key projection's bias has a gradient of 0 in exact arithmetic (softmax ignores a
                // score shift common to a row), so both sides are rounding noise there.
                assert!((x - y).abs() <= self.tol * scale + 1e-6, "grad {x} vs {y} (scale {scale})");
            }
            *self.compared += 1;
        }
    }

    fn rand3(shape: [usize; 3], seed: u64, device: &burn::tensor::Device) -> Tensor<3> {
        let n = shape.iter().product::<usize>();
        let v: Vec<f32> =
            (0..n).map(|i| (((i as u64 * 2_654_435_761 + seed * 97) % 2001) as f32 / 1000.0) - 1.0).collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    #[test]
    fn encoder_matches_burn_forward_and_gradients_with_a_mask() {
        let device = crate::default_device().autodiff();
        for norm_first in [true, false] {
            let tf = TransformerEncoderConfig::new(16, 32, 4, 2)
                .with_dropout(0.0)
                .with_norm_first(norm_first)
                .init(&device);
            let x = rand3([3, 7, 16], 1, &device).require_grad();
            // The last token is hidden from every query but itself, as the isolated state token is.
            let mut m = vec![false; 3 * 7 * 7];
            for b in 0..3 {
                for q in 0..6 {
                    m[b * 49 + q * 7 + 6] = true;
                }
            }
            let mask = Tensor::<3, Bool>::from_data(TensorData::new(m, [3, 7, 7]), &device);
            let ours = encoder_forward(&tf, x.clone(), Some(&mask));
            let theirs = tf.forward(TransformerEncoderInput::new(x.clone()).mask_attn(mask));
            close(ours.clone(), theirs.clone(), 1e-5);
            let w = rand3([3, 7, 16], 2, &device);
            let n = grads_close(&tf, &[&x], (ours * w.clone()).sum(), (theirs * w).sum(), 1e-4);
            // Per layer: q, k, v, out (weight + bias), the feed-forward's two linears, two LayerNorms' γ and β.
            assert_eq!(n, 2 * 16, "every parameter of both layers was compared");
        }
    }

    #[test]
    fn decoder_matches_burn_forward_and_gradients() {
        let device = crate::default_device().autodiff();
        let tf = TransformerDecoderConfig::new(16, 32, 4, 2).with_dropout(0.0).with_norm_first(true).init(&device);
        let target = rand3([2, 5, 16], 3, &device).require_grad();
        let memory = rand3([2, 9, 16], 4, &device).require_grad();
        let ours = decoder_forward(&tf, target.clone(), &memory);
        let theirs = tf.forward(TransformerDecoderInput::new(target.clone(), memory.clone()));
        close(ours.clone(), theirs.clone(), 1e-5);
        let w = rand3([2, 5, 16], 5, &device);
        let n = grads_close(&tf, &[&target, &memory], (ours * w.clone()).sum(), (theirs * w).sum(), 1e-4);
        // Per layer: two attentions (8 each), the feed-forward (4), three LayerNorms (2 each).
        assert_eq!(n, 2 * 26, "every parameter of both layers was compared");
    }

    #[test]
    fn inference_without_autodiff_matches_too() {
        let device = crate::default_device();
        let tf = TransformerEncoderConfig::new(16, 32, 4, 1).with_dropout(0.0).with_norm_first(true).init(&device);
        let x = rand3([2, 6, 16], 6, &device);
        close(encoder_forward(&tf, x.clone(), None), tf.forward(TransformerEncoderInput::new(x)), 1e-5);
    }
}
