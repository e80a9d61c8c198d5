//! The generalist's parameters ([`VlaModel`], a burn module): the prefix pass and the action expert.

use super::config::{StateAttention, StemActivation, VlaConfig};
use super::init::seeded_init;
use crate::kernels::transformer;
use burn::module::{Module, Param};
use burn::nn::transformer::{
    TransformerDecoder, TransformerDecoderConfig, TransformerEncoder, TransformerEncoderConfig,
};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The generalist's parameters (burn module).
#[derive(Module, Debug)]
pub struct VlaModel {
    /// Shared patch stem, first layer: p²·3 → d.
    pub patch_embed: Linear,
    /// FiLM of the patch stem by the instruction: mean language embedding → (γ, β), 2·d.
    pub patch_film: Linear,
    /// Shared patch stem, second layer: d → d.
    pub patch_out: Linear,
    /// Position + camera embedding of the patch tokens, [n_cam·(S/p)², d].
    pub img_pos_emb: Param<Tensor<2>>,
    /// Keypoint stem: per-pixel RGB → hidden (a 1×1 convolution).
    pub kp_in: Linear,
    /// FiLM of the keypoint stem's hidden layer by the instruction.
    pub kp_film: Linear,
    /// Hidden → one spatial-softmax logit map per keypoint.
    pub kp_logits: Linear,
    /// Activation of the keypoint stem (from the config; not a parameter).
    #[module(skip)]
    pub kp_activation: StemActivation,
    /// [`VlaConfig::state_attention`] (from the config; not a parameter).
    #[module(skip)]
    pub state_attention: StateAttention,
    /// Expected (x, y) of a keypoint → d.
    pub kp_embed: Linear,
    /// Identity of each (camera, keypoint) token, [n_cam·K, d].
    pub kp_cam_emb: Param<Tensor<2>>,
    /// Language token embedding (one-hot → d, no bias).
    pub lang_embed: Linear,
    /// Position embedding of the language tokens, [max_lang_tokens, d].
    pub lang_pos_emb: Param<Tensor<2>>,
    /// State token: normalized q_t → d.
    pub state_embed: Linear,
    /// Transformer over the prefix.
    pub prefix_tf: TransformerEncoder,
    /// Final norm of the prefix tokens.
    pub prefix_norm: LayerNorm,
    /// H learned action queries, [H, d].
    pub action_query_emb: Param<Tensor<2>>,
    /// Noisy action x_τ → d (flow head; unused input of zeros for regression).
    pub action_in: Linear,
    /// Flow time τ features → d.
    pub time_in: Linear,
    /// The action expert (self-attention over the chunk, cross-attention to the prefix).
    pub expert_tf: TransformerDecoder,
    /// d → d_a.
    pub action_out: Linear,
}

/// Hidden width of the per-pixel keypoint stem of new models. With ReLU, 16 units train 1.41× the samples/s of
/// the 32-unit GELU stem (`cargo bench -p routerlt-learn --bench vla_train`, BENCHMARKS.md "Generalist
/// training"); 8 would be faster still, but the generalist's measured task success is for 16.
pub const KEYPOINT_HIDDEN: usize = 16;

/// Image-plane coordinates in [−1, 1] of every pixel in the patch order of
/// [`PrefixInput::push`](super::PrefixInput::push) (patch row, patch column, row inside, column inside),
/// `[g²·p², 2]` as (x, y).
fn pixel_coords(g: usize, p: usize) -> Vec<f32> {
    let s = (g * p) as f32;
    let mut out = Vec::with_capacity(g * g * p * p * 2);
    for py in 0..g {
        for px in 0..g {
            for y in 0..p {
                for x in 0..p {
                    out.push(((px * p + x) as f32 + 0.5) / s * 2.0 - 1.0);
                    out.push(((py * p + y) as f32 + 0.5) / s * 2.0 - 1.0);
                }
            }
        }
    }
    out
}

/// act(h + γ ⊙ h + β) with (γ, β) the two halves of `film`'s last axis (FiLM around the identity, so an
/// untrained conditioner leaves the stem a plain MLP). `film` broadcasts over `h`'s middle axes.
fn film_act<const D: usize>(h: Tensor<D>, film: Tensor<D>, act: StemActivation) -> Tensor<D> {
    let mut halves = film.chunk(2, D - 1);
    let beta = halves.pop().unwrap_or_else(|| unreachable!("chunk(2) of an even width"));
    let gamma = halves.pop().unwrap_or_else(|| unreachable!("chunk(2) of an even width"));
    let x = h.clone() + h * gamma + beta;
    match act {
        StemActivation::Gelu => crate::kernels::model_gelu(x),
        StemActivation::Relu => burn::tensor::activation::relu(x),
    }
}

/// Sinusoidal features of the flow time τ ∈ [0, 1] (width `d`).
pub(super) fn time_features(tau: &[f32], d: usize) -> Vec<f32> {
    let half = d / 2;
    let mut out = vec![0.0; tau.len() * d];
    for (b, &t) in tau.iter().enumerate() {
        for i in 0..half {
            let f = (1000f32).powf(i as f32 / half.max(1) as f32);
            out[b * d + i] = (t * f).sin();
            out[b * d + half + i] = (t * f).cos();
        }
    }
    out
}

/// Initial value of the image tokens' position + camera table, [n_cam·(S/p)², d]: the first half of the channels
/// carries a fixed 2-D sine/cosine code of the patch's grid cell (x then y, d/8 frequencies kπ each), the second half
/// a seeded per-camera code. Where the target item is drives the whole approach; with ViT's N(0, 0.02²) start the
/// prefix sees no position at all until the table has grown, which a 2-core training budget cannot wait for.
fn image_position_code(cfg: &VlaConfig, seed: u64) -> Vec<f32> {
    let d = cfg.d_model;
    let g = cfg.image_size / cfg.patch;
    let freqs = (d / 8).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xca3e_7a00);
    let mut out = Vec::with_capacity(cfg.patch_tokens() * d);
    for _ in &cfg.cameras {
        let cam: Vec<f32> =
            (0..d - d / 2).map(|_| 0.5 * Distribution::<f32>::sample(&StandardNormal, &mut rng)).collect();
        for py in 0..g {
            for px in 0..g {
                let mut row = vec![0.0f32; d];
                for (axis, pos) in [(0, px), (1, py)] {
                    let u = (pos as f32 + 0.5) / g as f32;
                    for f in 0..freqs {
                        let w = std::f32::consts::PI * (f + 1) as f32 * u;
                        let base = axis * 2 * freqs + 2 * f;
                        if base + 1 < d / 2 {
                            row[base] = w.sin();
                            row[base + 1] = w.cos();
                        }
                    }
                }
                row[d / 2..].copy_from_slice(&cam);
                out.extend(row);
            }
        }
    }
    out
}

impl VlaModel {
    /// The device the parameters live on (a lazy parameter reports its device without being initialized):
    /// inference builds its input tensors there, so the device is chosen once, where the model is built or loaded.
    pub fn device(&self) -> Device {
        self.patch_embed.weight.lazy_device()
    }

    /// Fresh parameters for `cfg`, seeded.
    pub fn new(cfg: &VlaConfig, seed: u64, device: &Device) -> Self {
        let mut m = seeded_init(Self::skeleton(cfg, device), seed);
        m.img_pos_emb = Param::from_tensor(Tensor::<2>::from_data(
            TensorData::new(image_position_code(cfg, seed), [cfg.patch_tokens(), cfg.d_model]),
            device,
        ));
        m
    }

    /// The architecture of `cfg` with every parameter uninitialized (burn's lazy parameters): nothing the size of
    /// the model is allocated until a value is assigned, so a checkpoint's tensors are checked against it before
    /// any allocation a corrupted config.json could make huge, and the parameter count is known for free.
    pub fn skeleton(cfg: &VlaConfig, device: &Device) -> Self {
        let d = cfg.d_model;
        let z = |shape: [usize; 2]| Initializer::Zeros.init(shape, device);
        Self {
            patch_embed: LinearConfig::new(cfg.patch_dim(), d).init(device),
            patch_film: LinearConfig::new(d, 2 * d).init(device),
            patch_out: LinearConfig::new(d, d).init(device),
            img_pos_emb: z([cfg.patch_tokens(), d]),
            kp_in: LinearConfig::new(3, cfg.keypoint_hidden).init(device),
            kp_film: LinearConfig::new(d, 2 * cfg.keypoint_hidden).init(device),
            kp_logits: LinearConfig::new(cfg.keypoint_hidden, cfg.keypoints).init(device),
            kp_activation: cfg.keypoint_activation,
            state_attention: cfg.state_attention,
            kp_embed: LinearConfig::new(2, d).init(device),
            kp_cam_emb: z([cfg.cameras.len() * cfg.keypoints, d]),
            lang_embed: LinearConfig::new(cfg.vocab_size, d).with_bias(false).init(device),
            lang_pos_emb: z([cfg.max_lang_tokens, d]),
            state_embed: LinearConfig::new(cfg.proprio_dim, d).init(device),
            prefix_tf: TransformerEncoderConfig::new(d, cfg.d_ff, cfg.n_heads, cfg.prefix_layers)
                .with_dropout(0.0)
                .with_norm_first(true)
                .with_layer_norm_eps(crate::kernels::LAYER_NORM_EPS)
                .init(device),
            prefix_norm: LayerNormConfig::new(d).with_epsilon(crate::kernels::LAYER_NORM_EPS).init(device),
            action_query_emb: z([cfg.action_queries(), d]),
            action_in: LinearConfig::new(cfg.action_dim * cfg.actions_per_query, d).init(device),
            time_in: LinearConfig::new(d, d).init(device),
            expert_tf: TransformerDecoderConfig::new(d, cfg.d_ff, cfg.n_heads, cfg.expert_layers)
                .with_dropout(0.0)
                .with_norm_first(true)
                .with_layer_norm_eps(crate::kernels::LAYER_NORM_EPS)
                .init(device),
            action_out: LinearConfig::new(d, cfg.action_dim * cfg.actions_per_query).init(device),
        }
    }

    /// The prefix pass: `patches` [B, n_img, p²·3] (normalized pixels), `lang` [B, L_ℓ, V] one-hot, `state`
    /// [B, q] normalized → prefix tokens [B, L, d].
    ///
    /// The patch stem is a two-layer MLP whose hidden layer is FiLM-modulated by the instruction (RT-1's
    /// language-conditioned image tokenizer): "is this patch the named item" becomes a per-patch feature, so the
    /// prefix transformer only has to find and read out *where* it is. On its own it is neutral: first-action
    /// RMSE on x/y is ≈ 0.2 with and without it at 100 demonstrations.
    pub fn prefix(&self, patches: Tensor<3>, lang: Tensor<3>, state: Tensor<2>) -> Tensor<3> {
        let words = self.lang_embed.forward(lang);
        let lang_mean = words.clone().mean_dim(1); // [B, 1, d]
        let patches_kp = patches.clone();
        let h = film_act(
            self.patch_embed.forward(patches),
            self.patch_film.forward(lang_mean.clone()),
            StemActivation::Gelu,
        );
        let img = self.patch_out.forward(h) + self.img_pos_emb.val().unsqueeze::<3>();
        let kp = self.keypoint_tokens(patches_kp, &lang_mean);
        let lang = words + self.lang_pos_emb.val().unsqueeze::<3>();
        let st = self.state_embed.forward(state).unsqueeze_dim::<3>(1);
        let x = Tensor::cat(vec![img, kp, lang, st], 1);
        let ([b, l, _], device) = (x.dims(), x.device());
        let mask = (self.state_attention == StateAttention::Isolated).then(|| {
            // Row i, column j true = token i does not attend to token j: every token but the state token itself
            // is blind to the state token (the last); a masked score is −∞ in effect, its softmax weight exactly 0.
            let mask: Vec<bool> = (0..l * l).map(|k| k % l == l - 1 && k / l != l - 1).collect();
            Tensor::<2, Bool>::from_data(TensorData::new(mask, [l, l]), &device).unsqueeze::<3>().expand([b, l, l])
        });
        crate::kernels::model_layer_norm(&self.prefix_norm, transformer::encoder(&self.prefix_tf, x, mask))
    }

    /// Spatial-softmax keypoint tokens (deep visuomotor policies' keypoint layer): a language-FiLMed per-pixel
    /// MLP scores every pixel, a softmax over each camera's pixels turns each score map into an expected (x, y),
    /// and each point becomes one token. Patch tokens place an item to within a patch (a quarter of the view at
    /// S = 32); the expectation is sub-pixel, which is what reaching a 3 cm pre-grasp window from the agent view
    /// needs. Alone it does not move held-out success on random layouts (1/60 with and without it);
    /// it stays because the generalist's measured success with per-task layouts and DART demonstrations includes
    /// it, and removing it would need those numbers measured again.
    fn keypoint_tokens(&self, patches: Tensor<3>, lang_mean: &Tensor<3>) -> Tensor<3> {
        let [b, n_patch, pd] = patches.dims();
        let n_tok = self.kp_cam_emb.dims()[0];
        let k = self.kp_logits.weight.dims()[1];
        // Shapes are fixed by the config (validated at construction and load): K ≥ 1, one row per camera·K.
        let n_cam = (n_tok / k).max(1);
        let p = ((pd / 3) as f64).sqrt().round() as usize;
        let g = ((n_patch / n_cam) as f64).sqrt().round() as usize;
        let npx = g * g * p * p;
        let device = patches.device();
        let pix = patches.reshape([b, n_cam, npx, 3]);
        let film = self.kp_film.forward(lang_mean.clone()).unsqueeze_dim::<4>(1);
        let h = film_act(self.kp_in.forward(pix), film, self.kp_activation);
        let w = crate::kernels::model_softmax(self.kp_logits.forward(h), 2); // [B, n_cam, npx, K]
        let coords = Tensor::<2>::from_data(TensorData::new(pixel_coords(g, p), [npx, 2]), &device);
        let cx = coords.clone().narrow(1, 0, 1).reshape([1, 1, npx, 1]);
        let cy = coords.narrow(1, 1, 1).reshape([1, 1, npx, 1]);
        let ex = (w.clone() * cx).sum_dim(2).swap_dims(2, 3); // [B, n_cam, K, 1]
        let ey = (w * cy).sum_dim(2).swap_dims(2, 3);
        let xy = Tensor::cat(vec![ex, ey], 3).reshape([b, n_cam * k, 2]);
        self.kp_embed.forward(xy) + self.kp_cam_emb.val().unsqueeze::<3>()
    }

    /// The action expert: prefix tokens [B, L, d], x_τ [B, H, d_a] (zeros for regression), τ-features [B, d] →
    /// [B, H, d_a] (the normalized chunk for regression, the velocity u for flow matching).
    ///
    /// With several actions per query the chunk's row-major [H, d_a] layout is read as [H / A, A·d_a]: query j
    /// owns actions jA … jA + A − 1, so the grouping is a reshape both ways.
    pub fn expert(&self, prefix: Tensor<3>, x: Tensor<3>, time: Tensor<2>) -> Tensor<3> {
        let [b, h, da] = x.dims();
        let nq = self.action_query_emb.dims()[0].max(1);
        let x = x.reshape([b, nq, h * da / nq]);
        let q = self.action_query_emb.val().unsqueeze::<3>()
            + self.action_in.forward(x)
            + self.time_in.forward(time).unsqueeze_dim::<3>(1);
        let h_out = transformer::decoder(&self.expert_tf, q, prefix);
        self.action_out.forward(h_out).reshape([b, h, da])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenizer::Tokenizer;
    use crate::vla::tests::{synthetic_demos, tiny_vla};
    use crate::vla::{ActionHead, PrefixInput, Profile, config_for, horizon_weight};

    #[test]
    fn pixel_coordinates_follow_the_patch_order_of_push() {
        // g = 2 patches of p = 2 pixels per side: S = 4, pixel centres at ±0.25, ±0.75.
        let c = pixel_coords(2, 2);
        assert_eq!(c.len(), 16 * 2);
        assert_eq!((c[0], c[1]), (-0.75, -0.75)); // patch (0, 0), pixel (0, 0)
        assert_eq!((c[2], c[3]), (-0.25, -0.75)); // patch (0, 0), pixel (0, 1)
        assert_eq!((c[8], c[9]), (0.25, -0.75)); // patch (0, 1), pixel (0, 0)
        assert_eq!((c[30], c[31]), (0.75, 0.75)); // patch (1, 1), pixel (1, 1)
    }

    #[test]
    fn position_code_tells_every_patch_and_camera_apart() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let cfg = &t.vla.cfg;
        let code = image_position_code(cfg, 0);
        let rows: Vec<&[f32]> = code.chunks(cfg.d_model).collect();
        assert_eq!(rows.len(), cfg.patch_tokens());
        for i in 0..rows.len() {
            for j in i + 1..rows.len() {
                assert!(rows[i] != rows[j], "patch tokens {i} and {j} share a code");
            }
        }
        assert!((0..40).all(|k| horizon_weight(k + 1) < horizon_weight(k)) && horizon_weight(0) == 1.0);
    }

    #[test]
    fn query_j_owns_actions_j_a_to_j_a_plus_a_minus_1() {
        let demos = synthetic_demos(2, 4, 16, 4);
        let tok = Tokenizer::build(demos.tasks(), None);
        let mut cfg = config_for(&demos, &tok, Profile::Tiny, ActionHead::Regression, 6);
        cfg.actions_per_query = 3;
        let device = crate::default_device();
        let mut m = VlaModel::new(&cfg, 0, &device);
        // A head that ignores its input and writes slot r·d_a + c of every query as the value r·d_a + c.
        let (da, apq) = (cfg.action_dim, cfg.actions_per_query);
        m.action_out.weight = Param::from_tensor(Tensor::<2>::zeros([cfg.d_model, da * apq], &device));
        let pattern: Vec<f32> = (0..da * apq).map(|i| i as f32).collect();
        m.action_out.bias =
            Some(Param::from_tensor(Tensor::<1>::from_data(TensorData::new(pattern, [da * apq]), &device)));
        let f = &demos.episodes[0].frames[0];
        let mut pi = PrefixInput::default();
        pi.push(&cfg, &f.images, &tok.encode(&demos.episodes[0].task), &f.state);
        let (p, l, st) = pi.tensors(&cfg, &device);
        let out = m.expert(
            m.prefix(p, l, st),
            Tensor::<3>::zeros([1, cfg.horizon, da], &device),
            Tensor::<2>::zeros([1, cfg.d_model], &device),
        );
        assert_eq!(out.dims(), [1, 6, da]);
        let v = out.into_data().try_to_vec::<f32>().unwrap();
        for k in 0..cfg.horizon {
            for c in 0..da {
                assert_eq!(v[k * da + c], ((k % apq) * da + c) as f32, "chunk step {k}, dim {c}");
            }
        }
    }
}
