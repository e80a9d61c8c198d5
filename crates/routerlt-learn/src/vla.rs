//! Stage 1: the embedded SmolVLA-shaped generalist π_VLA, trained by behaviour cloning.
//!
//! # Architecture (SmolVLA's shape, sized for 2 CPU cores)
//!
//! ```text
//! camera k (S×S RGB) ─► p×p patches ─► shared patch stem (Linear) ─► + position/camera embedding ─┐
//! ℓ ─► word tokenizer (tokenizer.json) ─► one-hot ─► Linear ─► + position embedding ──────────────┤ prefix
//! q_t ─► normalize ─► Linear ─► one state token ─────────────────────────────────────────────────┘ (L tokens)
//!           │
//!           ▼ transformer encoder (self-attention over the prefix) + LayerNorm  =  prefix tokens  [L, d]
//!           │                                                        (what the RL-token encoder reads)
//!           ▼
//! action expert: H learned action queries (+ noisy actions and time for flow matching), a transformer decoder
//! whose cross-attention reads the prefix tokens ─► Linear ─► ã^VLA_t  (H × d_a, un-normalized)
//! ```
//!
//! The prefix pass ([`VlaModel::prefix`]) and the expert ([`VlaModel::expert`]) are separate calls, so a router
//! decision and a refill on the same observation share one prefix pass: the prefix tokens travel in
//! [`routerlt_core::Encoding::prefix`] and [`EmbeddedGeneralist::propose`] decodes from them.
//!
//! # Action head
//!
//! [`ActionHead::Flow`] is SmolVLA's flow matching (x_τ = τ·ε + (1−τ)·a, the expert predicts u = ε − a, and
//! inference integrates from τ = 1 to 0 with `steps` Euler steps, 10 by default); [`ActionHead::Regression`]
//! predicts the normalized chunk directly with a masked MSE. The default is chosen by measured task success (see
//! the crate README / BENCHMARKS.md for the numbers).
//!
//! # Checkpoint
//!
//! `RUN/vla/` holds `config.json` ([`VlaConfig`], including the state/action normalization statistics),
//! `model.safetensors` and `tokenizer.json` (see [`crate::checkpoint`]).

mod dagger;
mod data;
mod generalist;
mod init;

pub use dagger::{DaggerRollout, dagger_rollout};
pub use data::{DemoEpisode, DemoError, DemoFrame, DemoSet, frames_of, resize_rgb};
pub use generalist::{EmbeddedGeneralist, GeneralistError};
pub use init::seeded_init;

use crate::checkpoint::{self, CheckpointError};
use crate::limits;
use crate::tokenizer::Tokenizer;
use burn::module::{Module, Param};
use burn::nn::transformer::{
    TransformerDecoder, TransformerDecoderConfig, TransformerDecoderInput, TransformerEncoder,
    TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Checkpoint kind written into `config.json`.
pub const KIND: &str = "vla";
/// File name of the tokenizer inside a VLA checkpoint folder.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// How the action expert produces the chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "type", deny_unknown_fields)]
pub enum ActionHead {
    /// Direct regression of the normalized chunk (one expert pass).
    Regression,
    /// Flow matching, SmolVLA-style, integrated with `steps` Euler steps at inference.
    Flow {
        /// Euler steps (SmolVLA: 10).
        steps: usize,
    },
}

/// What the prefix's image and language tokens may attend to (issue 19: z_t must not see proprioception).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StateAttention {
    /// Full self-attention over image, keypoint, language and state tokens, so every prefix token can carry
    /// q_t. The serde default: a config without the field describes a generalist trained this way.
    #[default]
    Full,
    /// SmolVLA's block mask: image, keypoint and language tokens do not attend to the state token (which still
    /// attends to them, and which the action expert reads). Their outputs, and so z_t computed from them, are
    /// independent of q_t bit for bit: the phase selector's sole input is then image–language, as the paper states.
    Isolated,
}

/// Activation of a FiLM-modulated stem layer (the keypoint stem's is configurable).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StemActivation {
    /// GELU, as the rest of the model. The serde default: a config without the field describes a GELU stem.
    #[default]
    Gelu,
    /// ReLU, as the spatial-softmax layer of deep visuomotor policies: the stem runs on every pixel of every
    /// camera, and GELU's erf there is the largest elementwise cost of a training step.
    Relu,
}

/// State and action normalization statistics (fitted on the training demonstrations).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Mean of q_t.
    pub state_mean: Vec<f32>,
    /// Std of q_t.
    pub state_std: Vec<f32>,
    /// Mean of a_t.
    pub action_mean: Vec<f32>,
    /// Std of a_t.
    pub action_std: Vec<f32>,
}

/// Architecture and data layout of the generalist (stored as `config.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaConfig {
    /// Camera names, in observation order.
    pub cameras: Vec<String>,
    /// S: frames are resized to S×S before patching.
    pub image_size: usize,
    /// p: patch side (S must be a multiple of p).
    pub patch: usize,
    /// K: spatial-softmax keypoint tokens per camera.
    pub keypoints: usize,
    /// Hidden width of the per-pixel keypoint stem.
    #[serde(default = "legacy_keypoint_hidden")]
    pub keypoint_hidden: usize,
    /// Activation of the keypoint stem's hidden layer.
    #[serde(default)]
    pub keypoint_activation: StemActivation,
    /// Dimension of q_t.
    pub proprio_dim: usize,
    /// Whether image and language tokens attend to the state token.
    #[serde(default)]
    pub state_attention: StateAttention,
    /// d_a.
    pub action_dim: usize,
    /// H, the proposal horizon.
    pub horizon: usize,
    /// Consecutive actions decoded from one action-expert token: the expert attends over H / this many queries,
    /// each emitting that many actions (1 = SmolVLA's one query per action). Must divide H.
    #[serde(default = "one_action_per_query")]
    pub actions_per_query: usize,
    /// Token width d of the prefix and the expert.
    pub d_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Transformer layers over the prefix.
    pub prefix_layers: usize,
    /// Layers of the action expert.
    pub expert_layers: usize,
    /// Action head.
    pub head: ActionHead,
    /// Vocabulary size of the tokenizer (checked against `tokenizer.json`).
    pub vocab_size: usize,
    /// Language tokens per instruction (checked against `tokenizer.json`).
    pub max_lang_tokens: usize,
    /// Normalization statistics.
    pub normalization: Normalization,
}

fn one_action_per_query() -> usize {
    1
}

/// Keypoint stem width of a config without `keypoint_hidden`: 32, the width such a config's weights have.
fn legacy_keypoint_hidden() -> usize {
    32
}

impl VlaConfig {
    /// Action-expert tokens, H / actions_per_query.
    pub fn action_queries(&self) -> usize {
        self.horizon / self.actions_per_query.max(1)
    }

    /// Patches per camera, (S/p)².
    pub fn patches_per_camera(&self) -> usize {
        (self.image_size / self.patch).pow(2)
    }

    /// Patch tokens over all cameras.
    pub fn patch_tokens(&self) -> usize {
        self.cameras.len() * self.patches_per_camera()
    }

    /// Image tokens over all cameras: the patch tokens, then the keypoint tokens.
    pub fn image_tokens(&self) -> usize {
        self.cameras.len() * (self.patches_per_camera() + self.keypoints)
    }

    /// L, the prefix length: image tokens, language tokens, one state token.
    pub fn prefix_len(&self) -> usize {
        self.image_tokens() + self.max_lang_tokens + 1
    }

    /// Position of the state token inside the prefix (the last).
    pub fn state_index(&self) -> usize {
        self.prefix_len() - 1
    }

    /// Range of the language tokens inside the prefix (the RL-token encoder's image-only ablation drops it).
    pub fn lang_range(&self) -> std::ops::Range<usize> {
        self.image_tokens()..self.image_tokens() + self.max_lang_tokens
    }

    /// Values per patch, p²·3.
    pub fn patch_dim(&self) -> usize {
        self.patch * self.patch * 3
    }

    /// Check internal consistency; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: usize, n: &str| if v == 0 { Err(format!("`{n}` must be ≥ 1")) } else { Ok(()) };
        pos(self.image_size, "image_size")?;
        pos(self.patch, "patch")?;
        pos(self.proprio_dim, "proprio_dim")?;
        pos(self.action_dim, "action_dim")?;
        pos(self.horizon, "horizon")?;
        pos(self.actions_per_query, "actions_per_query")?;
        if !self.horizon.is_multiple_of(self.actions_per_query) {
            return Err(format!(
                "`actions_per_query` {} does not divide `horizon` {}",
                self.actions_per_query, self.horizon
            ));
        }
        pos(self.n_heads, "n_heads")?;
        pos(self.d_ff, "d_ff")?;
        pos(self.prefix_layers, "prefix_layers")?;
        pos(self.expert_layers, "expert_layers")?;
        pos(self.max_lang_tokens, "max_lang_tokens")?;
        pos(self.keypoints, "keypoints")?;
        pos(self.keypoint_hidden, "keypoint_hidden")?;
        if self.cameras.is_empty() {
            return Err("`cameras` must name at least one camera".into());
        }
        if !self.image_size.is_multiple_of(self.patch) {
            return Err(format!("`image_size` {} is not a multiple of `patch` {}", self.image_size, self.patch));
        }
        if self.d_model == 0 || !self.d_model.is_multiple_of(self.n_heads) {
            return Err(format!(
                "`d_model` {} must be a positive multiple of `n_heads` {}",
                self.d_model, self.n_heads
            ));
        }
        if let ActionHead::Flow { steps: 0 } = self.head {
            return Err("`head.steps` must be ≥ 1".into());
        }
        limits::check_at_most(&[
            (self.image_size, MAX_IMAGE_SIZE, "image_size"),
            (self.keypoints, limits::MAX_WIDTH, "keypoints"),
            (self.keypoint_hidden, limits::MAX_WIDTH, "keypoint_hidden"),
            (self.d_model, limits::MAX_WIDTH, "d_model"),
            (self.d_ff, limits::MAX_WIDTH, "d_ff"),
            (self.n_heads, limits::MAX_WIDTH, "n_heads"),
            (self.prefix_layers, limits::MAX_LAYERS, "prefix_layers"),
            (self.expert_layers, limits::MAX_LAYERS, "expert_layers"),
            (self.horizon, limits::MAX_WIDTH, "horizon"),
            (self.max_lang_tokens, limits::MAX_WIDTH, "max_lang_tokens"),
            (self.vocab_size, limits::MAX_VOCAB, "vocab_size"),
            (self.proprio_dim, limits::MAX_WIDTH, "proprio_dim"),
            (self.action_dim, limits::MAX_WIDTH, "action_dim"),
            (self.cameras.len(), 16, "cameras"),
        ])?;
        limits::check_param_budget(VlaModel::skeleton(self, &Device::flex()).num_params())?;
        let n = &self.normalization;
        if n.state_mean.len() != self.proprio_dim || n.state_std.len() != self.proprio_dim {
            return Err("`normalization.state_*` must have `proprio_dim` values".into());
        }
        if n.action_mean.len() != self.action_dim || n.action_std.len() != self.action_dim {
            return Err("`normalization.action_*` must have `action_dim` values".into());
        }
        if n.state_std.iter().chain(&n.action_std).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("`normalization.*_std` must be finite and > 0".into());
        }
        Ok(())
    }
}

/// Largest camera image side (pixels) a VLA config may ask for: the patch tokens grow with its square.
pub const MAX_IMAGE_SIZE: usize = 512;

/// Model size presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// For tests: trains in seconds.
    Tiny,
    /// The benchmark's generalist (≤ 8 min of training on 2 cores).
    Default,
}

/// Keypoint tokens per camera of a [`Profile`].
pub fn profile_keypoints(p: Profile) -> usize {
    match p {
        Profile::Tiny => 4,
        Profile::Default => 8,
    }
}

/// Sizes of a [`Profile`]: (image_size, patch, d_model, n_heads, d_ff, prefix_layers, expert_layers).
pub fn profile_sizes(p: Profile) -> (usize, usize, usize, usize, usize, usize, usize) {
    match p {
        Profile::Tiny => (16, 8, 32, 2, 64, 1, 1),
        Profile::Default => (32, 8, 64, 4, 128, 2, 2),
    }
}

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

/// Image-plane coordinates in [−1, 1] of every pixel in the patch order of [`PrefixInput::push`] (patch row, patch
/// column, row inside, column inside), `[g²·p², 2]` as (x, y).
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
        StemActivation::Gelu => burn::tensor::activation::gelu(x),
        StemActivation::Relu => burn::tensor::activation::relu(x),
    }
}

/// Sinusoidal features of the flow time τ ∈ [0, 1] (width `d`).
fn time_features(tau: &[f32], d: usize) -> Vec<f32> {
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

/// Weight of horizon step k in the behaviour-cloning loss, 1 / (1 + k/10): the first C_VLA actions are the ones a
/// chunked policy executes open-loop, the tail is replanned before it runs.
pub fn horizon_weight(k: usize) -> f32 {
    1.0 / (1.0 + k as f32 / 10.0)
}

impl VlaModel {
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
                .init(device),
            prefix_norm: LayerNormConfig::new(d).init(device),
            action_query_emb: z([cfg.action_queries(), d]),
            action_in: LinearConfig::new(cfg.action_dim * cfg.actions_per_query, d).init(device),
            time_in: LinearConfig::new(d, d).init(device),
            expert_tf: TransformerDecoderConfig::new(d, cfg.d_ff, cfg.n_heads, cfg.expert_layers)
                .with_dropout(0.0)
                .with_norm_first(true)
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
        let mut input = TransformerEncoderInput::new(x);
        if self.state_attention == StateAttention::Isolated {
            // Row i, column j true = token i does not attend to token j: every token but the state token itself
            // is blind to the state token (the last); a masked score is −∞ in effect, its softmax weight exactly 0.
            let mask: Vec<bool> = (0..l * l).map(|k| k % l == l - 1 && k / l != l - 1).collect();
            let mask = Tensor::<2, Bool>::from_data(TensorData::new(mask, [l, l]), &device);
            input = input.mask_attn(mask.unsqueeze::<3>().expand([b, l, l]));
        }
        self.prefix_norm.forward(self.prefix_tf.forward(input))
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
        let w = burn::tensor::activation::softmax(self.kp_logits.forward(h), 2); // [B, n_cam, npx, K]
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
        let h_out = self.expert_tf.forward(TransformerDecoderInput::new(q, prefix));
        self.action_out.forward(h_out).reshape([b, h, da])
    }
}

/// Host-side inputs for a batch, already normalized / patchified / one-hot.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PrefixInput {
    /// Batch size B.
    pub batch: usize,
    /// [B, n_img, p²·3].
    pub patches: Vec<f32>,
    /// [B, L_ℓ, V].
    pub lang: Vec<f32>,
    /// [B, q].
    pub state: Vec<f32>,
}

impl PrefixInput {
    /// Append one sample. `frames`: one S×S×3 u8 frame per camera; `tokens`: L_ℓ ids; `state`: raw q_t.
    pub fn push(&mut self, cfg: &VlaConfig, frames: &[Vec<u8>], tokens: &[u32], state: &[f32]) {
        let (s, p) = (cfg.image_size, cfg.patch);
        let g = s / p;
        for f in frames {
            for py in 0..g {
                for px in 0..g {
                    for y in 0..p {
                        for x in 0..p {
                            let i = ((py * p + y) * s + px * p + x) * 3;
                            for c in 0..3 {
                                // Pixels to ~zero mean, unit-ish scale.
                                self.patches.push((f32::from(f[i + c]) / 255.0 - 0.5) * 4.0);
                            }
                        }
                    }
                }
            }
        }
        let v = cfg.vocab_size;
        for &t in tokens {
            let start = self.lang.len();
            self.lang.resize(start + v, 0.0);
            self.lang[start + (t as usize).min(v - 1)] = 1.0;
        }
        let n = &cfg.normalization;
        self.state.extend(state.iter().zip(&n.state_mean).zip(&n.state_std).map(|((q, m), s)| (q - m) / s));
        self.batch += 1;
    }

    /// Move to tensors on `device`.
    pub fn tensors(&self, cfg: &VlaConfig, device: &Device) -> (Tensor<3>, Tensor<3>, Tensor<2>) {
        let b = self.batch;
        (
            Tensor::from_data(
                TensorData::new(self.patches.clone(), [b, cfg.patch_tokens(), cfg.patch_dim()]),
                device,
            ),
            Tensor::from_data(TensorData::new(self.lang.clone(), [b, cfg.max_lang_tokens, cfg.vocab_size]), device),
            Tensor::from_data(TensorData::new(self.state.clone(), [b, cfg.proprio_dim]), device),
        )
    }
}

/// Training hyper-parameters of stage 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaTrainConfig {
    /// Optimizer steps.
    pub steps: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Peak learning rate (Adam; linear warm-up over 5 % of the steps, cosine decay to 10 %).
    pub lr: f64,
    /// Seed of parameters, batches and flow noise.
    pub seed: u64,
    /// Gradient shards per step: the mini-batch is split into this many parts, each part's forward and backward
    /// pass runs on its own thread, and the gradients are summed (weighted so the sum is the whole batch's
    /// gradient). The trained weights depend on the shard count, not on how many cores run the shards; 1 is the
    /// single pass.
    #[serde(default = "crate::shard::single")]
    pub grad_shards: usize,
}

/// One point of the loss curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    /// Optimizer step.
    pub step: usize,
    /// Training loss (mean over the steps since the previous point).
    pub train: f32,
    /// Held-out loss, when a validation set is given and evaluated at this point.
    pub val: Option<f32>,
}

/// Outcome of [`train_vla`].
#[derive(Debug)]
pub struct TrainedVla {
    /// The trained generalist (inference backend).
    pub vla: Vla,
    /// Loss curve.
    pub curve: Vec<LossPoint>,
    /// Training samples per second (wall clock of the optimizer loop).
    pub samples_per_s: f64,
}

/// Build the prefix input and the target chunk for the given (episode, frame) samples.
fn make_batch(
    cfg: &VlaConfig,
    tok: &Tokenizer,
    demos: &DemoSet,
    samples: &[(usize, usize)],
) -> (PrefixInput, Vec<f32>, Vec<f32>) {
    let (h, da) = (cfg.horizon, cfg.action_dim);
    let n = &cfg.normalization;
    let mut input = PrefixInput::default();
    let mut actions = Vec::with_capacity(samples.len() * h * da);
    let mut mask = Vec::with_capacity(samples.len() * h);
    for &(e, t) in samples {
        let ep = &demos.episodes[e];
        let f = &ep.frames[t];
        input.push(cfg, &f.images, &tok.encode(&ep.task), &f.state);
        for k in 0..h {
            // Past the episode end the chunk repeats the last action with mask 0 (LeRobot's action_is_pad).
            let (j, m) =
                if t + k < ep.frames.len() { (t + k, horizon_weight(k)) } else { (ep.frames.len() - 1, 0.0) };
            let a = &ep.frames[j].action;
            actions.extend(a.iter().zip(&n.action_mean).zip(&n.action_std).map(|((a, m), s)| (a - m) / s));
            mask.push(m);
        }
    }
    (input, actions, mask)
}

/// Loss of one batch: masked, horizon-weighted MSE of the regression chunk or of the flow velocity (`mask`
/// holds [`horizon_weight`] for real steps and 0 past the episode end).
fn batch_loss(
    model: &VlaModel,
    cfg: &VlaConfig,
    input: &PrefixInput,
    actions: Vec<f32>,
    mask: Vec<f32>,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Tensor<1> {
    let denom = loss_denominator(mask.iter().sum(), cfg.action_dim);
    batch_loss_over(model, cfg, input, actions, mask, rng, device, denom)
}

/// The normalizer of [`batch_loss`]: the batch's total horizon weight × d_a.
fn loss_denominator(horizon_weight: f32, action_dim: usize) -> f32 {
    (horizon_weight * action_dim as f32).max(1.0)
}

/// [`batch_loss`]'s masked squared error divided by `denom` (a gradient shard divides by the whole batch's).
#[allow(clippy::too_many_arguments)]
fn batch_loss_over(
    model: &VlaModel,
    cfg: &VlaConfig,
    input: &PrefixInput,
    actions: Vec<f32>,
    mask: Vec<f32>,
    rng: &mut ChaCha8Rng,
    device: &Device,
    denom: f32,
) -> Tensor<1> {
    let (b, h, da) = (input.batch, cfg.horizon, cfg.action_dim);
    let (p, l, s) = input.tensors(cfg, device);
    let prefix = model.prefix(p, l, s);
    let target_a = Tensor::<3>::from_data(TensorData::new(actions.clone(), [b, h, da]), device);
    let mask_t = Tensor::<3>::from_data(TensorData::new(mask.clone(), [b, h, 1]), device);
    let (pred, target) = match cfg.head {
        ActionHead::Regression => {
            let x = Tensor::<3>::zeros([b, h, da], device);
            let time = Tensor::<2>::zeros([b, cfg.d_model], device);
            (model.expert(prefix, x, time), target_a)
        }
        ActionHead::Flow { .. } => {
            // SmolVLA: τ ~ Beta-like skew towards noise; a uniform τ is what we can seed cheaply and works here.
            let tau: Vec<f32> = (0..b).map(|_| rng.random_range(0.001f32..0.999)).collect();
            let eps: Vec<f32> = (0..b * h * da).map(|_| StandardNormal.sample(rng)).collect();
            let mut xt = vec![0.0; b * h * da];
            let mut u = vec![0.0; b * h * da];
            for i in 0..b * h * da {
                let t = tau[i / (h * da)];
                xt[i] = t * eps[i] + (1.0 - t) * actions[i];
                u[i] = eps[i] - actions[i];
            }
            let x = Tensor::<3>::from_data(TensorData::new(xt, [b, h, da]), device);
            let time =
                Tensor::<2>::from_data(TensorData::new(time_features(&tau, cfg.d_model), [b, cfg.d_model]), device);
            (model.expert(prefix, x, time), Tensor::<3>::from_data(TensorData::new(u, [b, h, da]), device))
        }
    };
    ((pred - target).square() * mask_t).sum().div_scalar(denom)
}

fn lr_at(step: usize, total: usize, peak: f64) -> f64 {
    let warm = (total / 20).max(1);
    if step < warm {
        return peak * (step + 1) as f64 / warm as f64;
    }
    let p = (step - warm) as f64 / (total - warm).max(1) as f64;
    peak * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
}

/// Train the generalist by behaviour cloning on `demos`. `val` (held-out episodes) is evaluated at every curve
/// point. `progress(step, loss)` is called after every optimizer step (for a progress bar).
pub fn train_vla(
    arch: VlaConfig,
    tokenizer: Tokenizer,
    demos: &DemoSet,
    val: Option<&DemoSet>,
    tc: &VlaTrainConfig,
    progress: impl FnMut(usize, f32),
) -> Result<TrainedVla, String> {
    train_vla_from(arch, tokenizer, None, demos, val, tc, progress)
}

/// [`train_vla`] continuing from `init`'s weights (a fresh optimizer and learning-rate schedule): the DAgger
/// rounds of stage 1 fine-tune the previous round's generalist on the aggregated data.
pub fn train_vla_from(
    arch: VlaConfig,
    tokenizer: Tokenizer,
    init: Option<&VlaModel>,
    demos: &DemoSet,
    val: Option<&DemoSet>,
    tc: &VlaTrainConfig,
    mut progress: impl FnMut(usize, f32),
) -> Result<TrainedVla, String> {
    arch.validate()?;
    tokenizer.validate()?;
    if tokenizer.vocab_size() != arch.vocab_size || tokenizer.max_len() != arch.max_lang_tokens {
        return Err("tokenizer does not match `vocab_size` / `max_lang_tokens`".into());
    }
    let total = demos.num_frames();
    if total == 0 || tc.batch_size == 0 || tc.steps == 0 {
        return Err("need at least one demonstration frame, batch_size ≥ 1 and steps ≥ 1".into());
    }
    if demos.cameras != arch.cameras || demos.image_size != arch.image_size {
        return Err("demonstrations were prepared for another camera layout or image size".into());
    }
    let device = Device::flex().autodiff();
    let mut model = VlaModel::new(&arch, tc.seed, &device);
    if let Some(init) = init {
        model = model.load_record(init.clone().into_record());
    }
    let mut optim =
        AdamConfig::new().with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(1.0))).init();
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0x5eed_0001);
    let mut curve = Vec::new();
    let every = (tc.steps / 50).max(1);
    let mut acc = (0.0f64, 0usize);
    let start = std::time::Instant::now();
    for step in 0..tc.steps {
        let samples: Vec<(usize, usize)> =
            (0..tc.batch_size).map(|_| demos.locate(rng.random_range(0..total)).unwrap_or((0, 0))).collect();
        let (lv, grads) = if tc.grad_shards <= 1 {
            let (input, actions, mask) = make_batch(&arch, &tokenizer, demos, &samples);
            let loss = batch_loss(&model, &arch, &input, actions, mask, &mut rng, &device);
            let lv: f32 = loss.clone().into_scalar::<f32>();
            (lv, GradientsParams::from_grads(loss.backward(), &model))
        } else {
            sharded_gradients(&model, &arch, &tokenizer, demos, &samples, tc.grad_shards, &mut rng)?
        };
        if !lv.is_finite() {
            return Err(format!("training diverged at step {step} (loss {lv})"));
        }
        model = optim.step(lr_at(step, tc.steps, tc.lr), model, grads);
        acc.0 += f64::from(lv);
        acc.1 += 1;
        progress(step + 1, lv);
        if (step + 1) % every == 0 || step + 1 == tc.steps {
            let v = val.filter(|v| v.num_frames() > 0).map(|v| {
                let m = model.valid();
                eval_loss(&m, &arch, &tokenizer, v, tc.seed)
            });
            curve.push(LossPoint { step: step + 1, train: (acc.0 / acc.1 as f64) as f32, val: v });
            acc = (0.0, 0);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let samples_per_s = (tc.steps * tc.batch_size) as f64 / secs.max(1e-9);
    Ok(TrainedVla { vla: Vla { cfg: arch, tokenizer, model: model.valid() }, curve, samples_per_s })
}

/// Loss and gradients of one mini-batch split into `shards` parts, one thread each ([`crate::shard`]); every
/// part divides by the whole batch's normalizer, so the summed gradient is the batch gradient up to rounding.
fn sharded_gradients(
    model: &VlaModel,
    cfg: &VlaConfig,
    tok: &Tokenizer,
    demos: &DemoSet,
    samples: &[(usize, usize)],
    shards: usize,
    rng: &mut ChaCha8Rng,
) -> Result<(f32, GradientsParams), String> {
    let parts: Vec<_> = crate::shard::split(samples, shards)
        .map(|part| (make_batch(cfg, tok, demos, part), ChaCha8Rng::seed_from_u64(rng.random())))
        .collect();
    let weight: f32 = parts.iter().map(|((_, _, m), _)| m.iter().sum::<f32>()).sum();
    let denom = loss_denominator(weight, cfg.action_dim);
    let device = Device::flex().autodiff();
    crate::shard::sharded_backward(model, parts, |copy, ((input, actions, mask), mut part_rng)| {
        batch_loss_over(copy, cfg, &input, actions, mask, &mut part_rng, &device, denom)
    })
}

/// Mean loss over (up to 512 seeded) frames of `demos` (inference backend, flow noise seeded).
pub fn eval_loss(model: &VlaModel, cfg: &VlaConfig, tok: &Tokenizer, demos: &DemoSet, seed: u64) -> f32 {
    let device = Device::flex();
    let total = demos.num_frames();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe7a1);
    let n = total.min(512);
    let stride = (total / n.max(1)).max(1);
    let idx: Vec<(usize, usize)> = (0..n).filter_map(|i| demos.locate(i * stride)).collect();
    let mut sum = 0.0f64;
    let mut cnt = 0usize;
    for chunk in idx.chunks(64) {
        let (input, actions, mask) = make_batch(cfg, tok, demos, chunk);
        let l = batch_loss(model, cfg, &input, actions, mask, &mut rng, &device).into_scalar::<f32>();
        sum += f64::from(l) * chunk.len() as f64;
        cnt += chunk.len();
    }
    (sum / cnt.max(1) as f64) as f32
}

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

    /// Load a checkpoint folder written by [`Self::save`]; config, tokenizer and every tensor shape are
    /// validated.
    pub fn load(dir: &Path) -> Result<Self, CheckpointError> {
        let ck = checkpoint::load::<VlaConfig>(dir, KIND)?;
        let cfg_path = dir.join(checkpoint::CONFIG_FILE);
        ck.config.validate().map_err(|message| CheckpointError::Config { path: cfg_path.clone(), message })?;
        let tok_path = dir.join(TOKENIZER_FILE);
        let tokenizer: Tokenizer = serde_json::from_slice(&ck.read_extra(TOKENIZER_FILE)?)
            .map_err(|e| CheckpointError::Config { path: tok_path.clone(), message: e.to_string() })?;
        tokenizer.validate().map_err(|message| CheckpointError::Config { path: tok_path.clone(), message })?;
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
        let device = Device::flex();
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
        let (p, l, s) = input.tensors(&self.cfg, &Device::flex());
        self.model.prefix(p, l, s)
    }

    /// Decode the H-step chunk(s) (un-normalized, row-major [B, H, d_a]) from prefix tokens. `noise_seed` seeds
    /// the flow head's initial noise (ignored by regression).
    pub fn decode(&self, prefix: Tensor<3>, noise_seed: u64) -> Vec<f32> {
        let device = Device::flex();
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

/// A [`VlaConfig`] for a data layout, with normalization fitted on `demos` and the tokenizer's vocabulary.
pub fn config_for(
    demos: &DemoSet,
    tokenizer: &Tokenizer,
    profile: Profile,
    head: ActionHead,
    horizon: usize,
) -> VlaConfig {
    let (image_size, patch, d_model, n_heads, d_ff, prefix_layers, expert_layers) = profile_sizes(profile);
    let (state_mean, state_std, action_mean, action_std) = demos.stats();
    VlaConfig {
        cameras: demos.cameras.clone(),
        image_size,
        patch,
        keypoints: profile_keypoints(profile),
        keypoint_hidden: KEYPOINT_HIDDEN,
        keypoint_activation: StemActivation::Relu,
        proprio_dim: demos.proprio_dim,
        state_attention: StateAttention::Isolated,
        action_dim: demos.action_dim,
        horizon,
        actions_per_query: 1,
        d_model,
        n_heads,
        d_ff,
        prefix_layers,
        expert_layers,
        head,
        vocab_size: tokenizer.vocab_size(),
        max_lang_tokens: tokenizer.max_len(),
        normalization: Normalization { state_mean, state_std, action_mean, action_std },
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A synthetic demonstration set whose action depends on the image (a bright square's position), the state
    /// and the instruction — so a model that ignores any of the three cannot fit it.
    pub(crate) fn synthetic_demos(episodes: usize, len: usize, size: usize, seed: u64) -> DemoSet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut set = DemoSet::new(vec!["agentview".into(), "wrist".into()], size, 3, 2);
        for e in 0..episodes {
            let task = if e % 2 == 0 { "pick up the butter" } else { "pick up the milk" };
            let sign = if e % 2 == 0 { 1.0 } else { -1.0 };
            let mut frames = Vec::new();
            for _ in 0..len {
                let cx = rng.random_range(0..size);
                let mut img = vec![0u8; size * size * 3];
                for y in 0..size {
                    img[(y * size + cx) * 3] = 255;
                }
                let state: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let action = vec![sign * (cx as f32 / size as f32), state[0] * 0.5];
                frames.push(DemoFrame { images: vec![img.clone(), img], state, action });
            }
            set.push(DemoEpisode { task: task.into(), frames }).unwrap();
        }
        set
    }

    pub(crate) fn tiny_vla(head: ActionHead, steps: usize, seed: u64) -> (TrainedVla, DemoSet) {
        tiny_vla_sharded(head, steps, seed, 1)
    }

    fn tiny_vla_sharded(head: ActionHead, steps: usize, seed: u64, grad_shards: usize) -> (TrainedVla, DemoSet) {
        let demos = synthetic_demos(8, 12, 16, seed);
        let tok = Tokenizer::build(demos.tasks(), None);
        let cfg = config_for(&demos, &tok, Profile::Tiny, head, 4);
        let tc = VlaTrainConfig { steps, batch_size: 16, lr: 3e-3, seed, grad_shards };
        (train_vla(cfg, tok, &demos, None, &tc, |_, _| {}).unwrap(), demos)
    }

    fn weights(t: &TrainedVla) -> Vec<f32> {
        let named = checkpoint::module_to_tensors(&t.vla.model);
        let names: Vec<String> = named.names().map(str::to_string).collect();
        names.iter().flat_map(|n| named.get(n).map(|t| t.data.clone()).unwrap_or_default()).collect()
    }

    #[test]
    fn sharded_gradients_are_the_batch_gradient() {
        let demos = synthetic_demos(8, 12, 16, 5);
        let tok = Tokenizer::build(demos.tasks(), None);
        let cfg = config_for(&demos, &tok, Profile::Tiny, ActionHead::Regression, 4);
        let device = Device::flex().autodiff();
        let model = VlaModel::new(&cfg, 5, &device);
        // Ends of episodes included, so the shards' horizon masks differ.
        let samples: Vec<(usize, usize)> = (0..7).map(|i| (i % 8, (5 * i) % 12)).collect();
        let (input, actions, mask) = make_batch(&cfg, &tok, &demos, &samples);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let loss = batch_loss(&model, &cfg, &input, actions, mask, &mut rng, &device);
        let whole_loss = loss.clone().into_scalar::<f32>();
        let whole = GradientsParams::from_grads(loss.backward(), &model);
        let (shard_loss, sharded) = sharded_gradients(&model, &cfg, &tok, &demos, &samples, 3, &mut rng).unwrap();
        assert!((whole_loss - shard_loss).abs() < 1e-5 * whole_loss.abs().max(1.0), "{whole_loss} vs {shard_loss}");
        assert_eq!(sharded.len(), whole.len(), "every parameter the single pass trains gets a sharded gradient");
        assert_eq!(whole.len(), burn::module::list_param_ids(&model).len());
        let params = [
            (model.patch_embed.weight.id, "patch_embed.weight"),
            (model.state_embed.weight.id, "state_embed.weight"),
            (model.action_out.weight.id, "action_out.weight"),
            (model.kp_in.weight.id, "kp_in.weight"),
            (model.action_query_emb.id, "action_query_emb"),
            (model.img_pos_emb.id, "img_pos_emb"),
            (model.lang_pos_emb.id, "lang_pos_emb"),
            (model.kp_cam_emb.id, "kp_cam_emb"),
        ];
        let grad = |g: &GradientsParams, id, name: &str, from: &str| -> Vec<f32> {
            g.get::<2>(id)
                .unwrap_or_else(|| panic!("{name}: no gradient from {from}"))
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        for (id, name) in params {
            let g1 = grad(&whole, id, name, "the single pass");
            let g3 = grad(&sharded, id, name, "the shards");
            let scale = g1.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(1e-6);
            let diff = g1.iter().zip(&g3).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(diff < 1e-4 * scale, "{name}: gradients differ by {diff} (scale {scale})");
        }
    }

    #[test]
    fn sharded_training_learns_and_is_bitwise_deterministic() {
        let (a, demos) = tiny_vla_sharded(ActionHead::Regression, 200, 2, 2);
        let (b, _) = tiny_vla_sharded(ActionHead::Regression, 200, 2, 2);
        assert_eq!(weights(&a), weights(&b));
        let l = eval_loss(&a.vla.model, &a.vla.cfg, &a.vla.tokenizer, &demos, 0);
        assert!(l < 0.8, "train-set loss {l} after 200 sharded steps");
    }

    #[test]
    fn regression_head_learns_and_beats_the_mean() {
        let (t, demos) = tiny_vla(ActionHead::Regression, 400, 1);
        let first = t.curve.first().unwrap().train;
        let last = t.curve.last().unwrap().train;
        // Normalized targets: predicting the mean gives ≈ 1; learning must get clearly below it.
        assert!(last < 0.5 * first.max(1.0), "loss {first} → {last}");
        let l = eval_loss(&t.vla.model, &t.vla.cfg, &t.vla.tokenizer, &demos, 0);
        assert!(l < 0.6, "train-set loss {l}");
    }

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
    fn training_is_bitwise_deterministic() {
        let (a, _) = tiny_vla(ActionHead::Flow { steps: 3 }, 5, 7);
        let (b, _) = tiny_vla(ActionHead::Flow { steps: 3 }, 5, 7);
        assert_eq!(checkpoint::module_to_tensors(&a.vla.model), checkpoint::module_to_tensors(&b.vla.model));
        assert_eq!(a.curve, b.curve);
    }

    #[test]
    fn save_load_round_trip_gives_identical_proposals() {
        let (t, demos) = tiny_vla(ActionHead::Flow { steps: 4 }, 3, 3);
        let dir = tempfile::tempdir().unwrap();
        t.vla.save(&dir.path().join("vla")).unwrap();
        let back = Vla::load(&dir.path().join("vla")).unwrap();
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
        Vla::load(&p).unwrap_err().to_string()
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
        assert!(c.validate().unwrap_err().contains("parameters"));
    }

    #[test]
    fn a_config_within_bounds_that_disagrees_with_the_weights_fails_on_the_first_tensor_without_allocating_it() {
        // d_model 4096 with 64 + 64 layers is ≈ 10¹⁰ parameters (tens of GB eagerly); the skeleton costs nothing
        // and loading stops at the first tensor whose shape differs.
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut c = t.vla.cfg.clone();
        (c.d_model, c.d_ff, c.prefix_layers, c.expert_layers) = (4096, 4096, 64, 64);
        let skeleton = VlaModel::skeleton(&c, &Device::flex());
        assert!(skeleton.num_params() > 5_000_000_000);
        let tensors = checkpoint::module_to_tensors(&t.vla.model);
        let err = checkpoint::load_module(skeleton, &tensors, Path::new("x/model.safetensors")).unwrap_err();
        assert!(matches!(err, CheckpointError::ShapeMismatch { .. }), "{err}");
    }

    #[test]
    fn config_validation_names_fields() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut c = t.vla.cfg.clone();
        c.patch = 5;
        assert!(c.validate().unwrap_err().contains("patch"));
        let mut c = t.vla.cfg.clone();
        c.normalization.action_std[0] = 0.0;
        assert!(c.validate().unwrap_err().contains("std"));
        let mut c = t.vla.cfg.clone();
        c.actions_per_query = 3; // H = 4
        assert!(c.validate().unwrap_err().contains("actions_per_query"));
        let mut c = t.vla.cfg.clone();
        c.keypoint_hidden = 0;
        assert!(c.validate().unwrap_err().contains("keypoint_hidden"));
    }

    #[test]
    fn configs_without_the_keypoint_stem_fields_load_as_the_first_stem() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut v = serde_json::to_value(&t.vla.cfg).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("keypoint_hidden");
        o.remove("keypoint_activation");
        let back: VlaConfig = serde_json::from_value(v).unwrap();
        assert_eq!((back.keypoint_hidden, back.keypoint_activation), (32, StemActivation::Gelu));
    }

    #[test]
    fn the_keypoint_activation_is_restored_from_the_config_and_used() {
        let (t, demos) = tiny_vla(ActionHead::Regression, 20, 3);
        assert_eq!(t.vla.cfg.keypoint_activation, StemActivation::Relu);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("vla");
        t.vla.save(&p).unwrap();
        let mut back = Vla::load(&p).unwrap();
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

    #[test]
    fn grouped_action_queries_decode_the_whole_chunk_in_order_and_learn() {
        let demos = synthetic_demos(8, 12, 16, 4);
        let tok = Tokenizer::build(demos.tasks(), None);
        let mut cfg = config_for(&demos, &tok, Profile::Tiny, ActionHead::Regression, 4);
        cfg.actions_per_query = 2;
        let tc = VlaTrainConfig { steps: 400, batch_size: 16, lr: 3e-3, seed: 4, grad_shards: 1 };
        let t = train_vla(cfg, tok, &demos, None, &tc, |_, _| {}).unwrap();
        assert_eq!(t.vla.model.action_query_emb.dims(), [2, t.vla.cfg.d_model], "H / 2 expert tokens");
        let l = eval_loss(&t.vla.model, &t.vla.cfg, &t.vla.tokenizer, &demos, 0);
        assert!(l < 0.6, "train-set loss {l}");
        let ep = &demos.episodes[0];
        let f = &ep.frames[0];
        let a = t.vla.decode(t.vla.prefix_tokens(&t.vla.prefix_input(&f.images, &ep.task, &f.state)), 0);
        assert_eq!(a.len(), 4 * 2);
        // Checkpoints carry the grouping: a round trip gives the same proposal.
        let dir = tempfile::tempdir().unwrap();
        t.vla.save(&dir.path().join("vla")).unwrap();
        let back = Vla::load(&dir.path().join("vla")).unwrap();
        assert_eq!(back.cfg.actions_per_query, 2);
        let b = back.decode(back.prefix_tokens(&back.prefix_input(&f.images, &ep.task, &f.state)), 0);
        assert_eq!(a, b);
    }

    #[test]
    fn query_j_owns_actions_j_a_to_j_a_plus_a_minus_1() {
        let demos = synthetic_demos(2, 4, 16, 4);
        let tok = Tokenizer::build(demos.tasks(), None);
        let mut cfg = config_for(&demos, &tok, Profile::Tiny, ActionHead::Regression, 6);
        cfg.actions_per_query = 3;
        let device = Device::flex();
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

    #[test]
    fn configs_without_actions_per_query_load_as_one_query_per_action() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut v = serde_json::to_value(&t.vla.cfg).unwrap();
        v.as_object_mut().unwrap().remove("actions_per_query");
        let back: VlaConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back.actions_per_query, 1);
        assert_eq!(back, t.vla.cfg);
    }
}
