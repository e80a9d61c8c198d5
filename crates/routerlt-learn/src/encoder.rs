//! Stage 2: the RL-token representation encoder E_φ (RLT), z_t = E_φ(prefix tokens of the frozen VLA).
//!
//! As the paper describes it:
//!
//! - a learned token e_rl is appended to the (frozen, detached) prefix tokens of the generalist;
//! - self-attention runs over the augmented sequence (a small transformer encoder of width d_z, after a linear
//!   projection d → d_z of the prefix tokens plus a learned position embedding);
//! - z_t is the hidden state at the appended position (d_z configurable, default 64);
//! - a *parallel* decoder reconstructs every input prefix token from learned per-position queries conditioned on
//!   z_t (z_t is prepended to the queries as one extra token and a transformer runs over [z_t; queries]); the loss
//!   is the MSE against the prefix tokens;
//! - after training the decoder is dropped ([`TrainedEncoder::encoder`] keeps only E_φ) and the encoder is frozen
//!   (it lives on the inference backend, no gradients).
//!
//! `image_only` (the paper's ablation) removes the language tokens from the encoder's input and from the
//! reconstruction target; image and state tokens stay.
//!
//! The baseline every reconstruction error is reported against is the trivial mean-token predictor: the
//! per-position mean of the training prefix tokens ([`mean_token_mse`]).

use crate::checkpoint::{self, CheckpointError};
use crate::limits;
use crate::vla::{DemoSet, Vla, seeded_init};
use burn::module::{Module, Param};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Checkpoint kind written into `config.json`.
pub const KIND: &str = "encoder";

/// Configuration of E_φ (stored as `config.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// d, the width of the VLA's prefix tokens.
    pub d_prefix: usize,
    /// L, the length of the VLA's prefix.
    pub prefix_len: usize,
    /// Positions of the language tokens inside the prefix (dropped when `image_only`).
    pub lang_start: usize,
    /// Number of language tokens.
    pub lang_len: usize,
    /// The image-only ablation: the encoder does not see the language tokens.
    pub image_only: bool,
    /// Position of the VLA's state token, left out of the encoder's input: set for a generalist whose state token
    /// is isolated ([`StateAttention::Isolated`](crate::vla::StateAttention)), so z_t is computed from the
    /// image–language prefix only. `None` (the serde default): the encoder reads every prefix token.
    #[serde(default)]
    pub state_token: Option<usize>,
    /// d_z, the width of z_t (default 64).
    pub d_z: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Encoder layers.
    pub layers: usize,
    /// Decoder layers (training only).
    pub decoder_layers: usize,
}

impl EncoderConfig {
    /// A default-sized encoder for a VLA.
    pub fn for_vla(vla: &Vla, image_only: bool, d_z: usize) -> Self {
        let r = vla.cfg.lang_range();
        Self {
            d_prefix: vla.cfg.d_model,
            prefix_len: vla.cfg.prefix_len(),
            lang_start: r.start,
            lang_len: r.len(),
            image_only,
            state_token: vla.isolates_state().then(|| vla.cfg.state_index()),
            d_z,
            n_heads: 4,
            d_ff: 2 * d_z,
            layers: 2,
            decoder_layers: 2,
        }
    }

    /// Indices of the prefix tokens the encoder reads, in order.
    pub fn input_indices(&self) -> Vec<usize> {
        (0..self.prefix_len)
            .filter(|&i| !(self.image_only && i >= self.lang_start && i < self.lang_start + self.lang_len))
            .filter(|&i| Some(i) != self.state_token)
            .collect()
    }

    /// Check internal consistency; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if self.d_z == 0 || self.n_heads == 0 || !self.d_z.is_multiple_of(self.n_heads) {
            return Err(format!("`d_z` {} must be a positive multiple of `n_heads` {}", self.d_z, self.n_heads));
        }
        if self.d_prefix == 0
            || self.prefix_len == 0
            || self.layers == 0
            || self.decoder_layers == 0
            || self.d_ff == 0
        {
            return Err("`d_prefix`, `prefix_len`, `layers`, `decoder_layers`, `d_ff` must be ≥ 1".into());
        }
        if self.lang_start + self.lang_len > self.prefix_len {
            return Err("`lang_start + lang_len` exceeds `prefix_len`".into());
        }
        limits::check_at_most(&[
            (self.d_z, limits::MAX_WIDTH, "d_z"),
            (self.d_prefix, limits::MAX_WIDTH, "d_prefix"),
            (self.prefix_len, limits::MAX_WIDTH, "prefix_len"),
            (self.d_ff, limits::MAX_WIDTH, "d_ff"),
            (self.n_heads, limits::MAX_WIDTH, "n_heads"),
            (self.layers, limits::MAX_LAYERS, "layers"),
            (self.decoder_layers, limits::MAX_LAYERS, "decoder_layers"),
        ])?;
        limits::check_param_budget(RlTokenEncoder::skeleton(self, &Device::flex()).num_params())?;
        Ok(())
    }

    /// Check that a VLA produces the prefix this encoder was trained on.
    pub fn check_vla(&self, vla: &Vla) -> Result<(), String> {
        let r = vla.cfg.lang_range();
        if vla.cfg.d_model != self.d_prefix
            || vla.cfg.prefix_len() != self.prefix_len
            || r.start != self.lang_start
            || r.len() != self.lang_len
        {
            return Err(format!(
                "encoder expects prefix {}×{} (language at {}..{}), the VLA produces {}×{} (language at {:?})",
                self.prefix_len,
                self.d_prefix,
                self.lang_start,
                self.lang_start + self.lang_len,
                vla.cfg.prefix_len(),
                vla.cfg.d_model,
                r
            ));
        }
        // An encoder that reads an isolated state token would hand q_t to the router again; one that skips a
        // token the VLA does not isolate would read a different prefix than it was trained on.
        let state = vla.isolates_state().then(|| vla.cfg.state_index());
        if self.state_token != state {
            return Err(format!(
                "encoder `state_token` is {:?}, the VLA's state attention ({:?}) needs {state:?}",
                self.state_token, vla.cfg.state_attention
            ));
        }
        Ok(())
    }
}

/// E_φ: prefix tokens → z_t.
#[derive(Module, Debug)]
pub struct RlTokenEncoder {
    /// Prefix token d → d_z.
    pub in_proj: Linear,
    /// Position embedding of the kept prefix tokens, [L_in, d_z].
    pub pos_emb: Param<Tensor<2>>,
    /// e_rl, the learned RL token, [1, d_z].
    pub rl_token_emb: Param<Tensor<2>>,
    /// Self-attention over [prefix; e_rl].
    pub tf: TransformerEncoder,
    /// Final norm (z_t is its output at the e_rl position).
    pub norm: LayerNorm,
}

/// The parallel reconstruction decoder (training only).
#[derive(Module, Debug)]
pub struct RlTokenDecoder {
    /// Learned per-position queries, [L_in, d_z].
    pub query_emb: Param<Tensor<2>>,
    /// z_t → conditioning token.
    pub z_proj: Linear,
    /// Self-attention over [z_t; queries].
    pub tf: TransformerEncoder,
    /// d_z → d.
    pub out: Linear,
}

impl RlTokenEncoder {
    /// Fresh, seeded parameters.
    pub fn new(cfg: &EncoderConfig, seed: u64, device: &Device) -> Self {
        seeded_init(Self::skeleton(cfg, device), seed)
    }

    /// The architecture with uninitialized (lazy) parameters: what a checkpoint is loaded into, so its tensors
    /// are checked before anything config-sized is allocated (see `VlaModel::skeleton`).
    pub fn skeleton(cfg: &EncoderConfig, device: &Device) -> Self {
        let l_in = cfg.input_indices().len();
        Self {
            in_proj: LinearConfig::new(cfg.d_prefix, cfg.d_z).init(device),
            pos_emb: Initializer::Zeros.init([l_in, cfg.d_z], device),
            rl_token_emb: Initializer::Zeros.init([1, cfg.d_z], device),
            tf: TransformerEncoderConfig::new(cfg.d_z, cfg.d_ff, cfg.n_heads, cfg.layers)
                .with_dropout(0.0)
                .with_norm_first(true)
                .init(device),
            norm: LayerNormConfig::new(cfg.d_z).init(device),
        }
    }

    /// z_t [B, d_z] from the kept prefix tokens [B, L_in, d].
    pub fn forward(&self, tokens: Tensor<3>) -> Tensor<2> {
        let [b, l, _] = tokens.dims();
        let x = self.in_proj.forward(tokens) + self.pos_emb.val().unsqueeze::<3>();
        let d_z = x.dims()[2];
        let e = self.rl_token_emb.val().unsqueeze::<3>().expand([b, 1, d_z]);
        let h = self.tf.forward(TransformerEncoderInput::new(Tensor::cat(vec![x, e], 1)));
        self.norm.forward(h.narrow(1, l, 1)).reshape([b, d_z])
    }
}

impl RlTokenDecoder {
    /// Fresh, seeded parameters.
    pub fn new(cfg: &EncoderConfig, seed: u64, device: &Device) -> Self {
        let l_in = cfg.input_indices().len();
        let m = Self {
            query_emb: Initializer::Zeros.init([l_in, cfg.d_z], device),
            z_proj: LinearConfig::new(cfg.d_z, cfg.d_z).init(device),
            tf: TransformerEncoderConfig::new(cfg.d_z, cfg.d_ff, cfg.n_heads, cfg.decoder_layers)
                .with_dropout(0.0)
                .with_norm_first(true)
                .init(device),
            out: LinearConfig::new(cfg.d_z, cfg.d_prefix).init(device),
        };
        seeded_init(m, seed)
    }

    /// Reconstructed prefix tokens [B, L_in, d] from z_t [B, d_z].
    pub fn forward(&self, z: Tensor<2>) -> Tensor<3> {
        let [b, d_z] = z.dims();
        let l = self.query_emb.dims()[0];
        let q = self.query_emb.val().unsqueeze::<3>().expand([b, l, d_z]);
        let c = self.z_proj.forward(z).unsqueeze_dim::<3>(1);
        let h = self.tf.forward(TransformerEncoderInput::new(Tensor::cat(vec![c, q], 1)));
        self.out.forward(h.narrow(1, 1, l))
    }
}

#[derive(Module, Debug)]
struct AutoEncoder {
    enc: RlTokenEncoder,
    dec: RlTokenDecoder,
}

/// Training hyper-parameters of stage 2.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderTrainConfig {
    /// Optimizer steps.
    pub steps: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Learning rate (Adam, cosine decay to 10 %).
    pub lr: f64,
    /// Seed.
    pub seed: u64,
    /// Gradient shards per step, one thread each ([`crate::shard`]; the weights depend on the count, not the cores).
    #[serde(default = "crate::shard::single")]
    pub grad_shards: usize,
}

/// Prefix tokens of every frame of a demo set, computed once with the frozen VLA: [N, L_in, d] row-major.
pub struct PrefixCache {
    /// N frames.
    pub n: usize,
    /// Tokens per frame (L_in).
    pub len: usize,
    /// Width d.
    pub dim: usize,
    /// Values.
    pub data: Vec<f32>,
}

/// Run the frozen VLA's prefix over up to `max_frames` evenly spaced frames of `demos` and keep the encoder's
/// input tokens.
pub fn prefix_cache(vla: &Vla, cfg: &EncoderConfig, demos: &DemoSet, max_frames: usize) -> PrefixCache {
    let total = demos.num_frames();
    let n = total.min(max_frames.max(1));
    let stride = (total / n.max(1)).max(1);
    let keep = cfg.input_indices();
    let device = Device::flex();
    let idx_t = Tensor::<1, Int>::from_data(
        TensorData::new(keep.iter().map(|&i| i as i64).collect(), [keep.len()]),
        &device,
    );
    let mut data = Vec::with_capacity(n * keep.len() * cfg.d_prefix);
    let frames: Vec<(usize, usize)> = (0..n).filter_map(|i| demos.locate(i * stride)).collect();
    for chunk in frames.chunks(64) {
        let mut input = crate::vla::PrefixInput::default();
        for &(e, t) in chunk {
            let ep = &demos.episodes[e];
            let f = &ep.frames[t];
            input.push(&vla.cfg, &f.images, &vla.tokenizer.encode(&ep.task), &f.state);
        }
        let p = vla.prefix_tokens(&input).select(1, idx_t.clone());
        data.extend(p.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default());
    }
    PrefixCache { n: frames.len(), len: keep.len(), dim: cfg.d_prefix, data }
}

/// MSE of the trivial mean-token predictor (per-position mean of `train`) on `eval`.
pub fn mean_token_mse(train: &PrefixCache, eval: &PrefixCache) -> f32 {
    let w = train.len * train.dim;
    let mut mean = vec![0f64; w];
    for i in 0..train.n {
        for (m, v) in mean.iter_mut().zip(&train.data[i * w..(i + 1) * w]) {
            *m += f64::from(*v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= train.n.max(1) as f64);
    let mut se = 0f64;
    for i in 0..eval.n {
        for (m, v) in mean.iter().zip(&eval.data[i * w..(i + 1) * w]) {
            se += (f64::from(*v) - m).powi(2);
        }
    }
    (se / (eval.n * w).max(1) as f64) as f32
}

/// Outcome of [`train_encoder`].
#[derive(Debug)]
pub struct TrainedEncoder {
    /// Config.
    pub cfg: EncoderConfig,
    /// E_φ, frozen (inference backend); the decoder is dropped.
    pub encoder: RlTokenEncoder,
    /// (step, train MSE) points.
    pub curve: Vec<(usize, f32)>,
    /// Reconstruction MSE on the held-out cache (the training cache when none is given).
    pub recon_mse: f32,
    /// The mean-token predictor's MSE on the same cache.
    pub mean_token_mse: f32,
}

fn recon_mse(enc: &RlTokenEncoder, dec: &RlTokenDecoder, c: &PrefixCache) -> f32 {
    let device = Device::flex();
    let w = c.len * c.dim;
    let mut se = 0f64;
    for start in (0..c.n).step_by(128) {
        let b = (c.n - start).min(128);
        let x = Tensor::<3>::from_data(
            TensorData::new(c.data[start * w..(start + b) * w].to_vec(), [b, c.len, c.dim]),
            &device,
        );
        let r = dec.forward(enc.forward(x.clone()));
        se += f64::from((r - x).square().sum().into_scalar::<f32>());
    }
    (se / (c.n * w).max(1) as f64) as f32
}

/// Train E_φ and its decoder on cached prefix tokens; returns the frozen encoder and the reconstruction error on
/// `val` (or `train`) next to the mean-token baseline.
pub fn train_encoder(
    cfg: EncoderConfig,
    train: &PrefixCache,
    val: Option<&PrefixCache>,
    tc: &EncoderTrainConfig,
    mut progress: impl FnMut(usize, f32),
) -> Result<TrainedEncoder, String> {
    cfg.validate()?;
    let l_in = cfg.input_indices().len();
    if train.n == 0 || train.len != l_in || train.dim != cfg.d_prefix {
        return Err(format!(
            "prefix cache is {}×{}×{}, the encoder expects N≥1 × {l_in} × {}",
            train.n, train.len, train.dim, cfg.d_prefix
        ));
    }
    if tc.steps == 0 || tc.batch_size == 0 {
        return Err("steps and batch_size must be ≥ 1".into());
    }
    let device = Device::flex().autodiff();
    let mut ae = AutoEncoder {
        enc: RlTokenEncoder::new(&cfg, tc.seed, &device),
        dec: RlTokenDecoder::new(&cfg, tc.seed ^ 0xdec0, &device),
    };
    let mut optim =
        AdamConfig::new().with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(1.0))).init();
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0xe1c0);
    let w = l_in * cfg.d_prefix;
    let every = (tc.steps / 50).max(1);
    let mut curve = Vec::new();
    let mut acc = (0f64, 0usize);
    for step in 0..tc.steps {
        let mut buf = Vec::with_capacity(tc.batch_size * w);
        for _ in 0..tc.batch_size {
            let i = rng.random_range(0..train.n);
            buf.extend_from_slice(&train.data[i * w..(i + 1) * w]);
        }
        let (lv, grads) = if tc.grad_shards <= 1 {
            let x = Tensor::<3>::from_data(TensorData::new(buf, [tc.batch_size, l_in, cfg.d_prefix]), &device);
            let r = ae.dec.forward(ae.enc.forward(x.clone()));
            let loss = (r - x).square().mean();
            let lv = loss.clone().into_scalar::<f32>();
            (lv, GradientsParams::from_grads(loss.backward(), &ae))
        } else {
            // Each part's squared error over the whole batch's element count: the parts sum to the batch mean.
            let whole = buf.len() as f32;
            let rows: Vec<&[f32]> = buf.chunks(w).collect();
            let parts: Vec<Vec<f32>> = crate::shard::split(&rows, tc.grad_shards).map(<[&[f32]]>::concat).collect();
            crate::shard::sharded_backward(&ae, parts, |copy, part| {
                let b = part.len() / w;
                let x = Tensor::<3>::from_data(TensorData::new(part, [b, l_in, cfg.d_prefix]), &device);
                let r = copy.dec.forward(copy.enc.forward(x.clone()));
                (r - x).square().sum().div_scalar(whole)
            })?
        };
        if !lv.is_finite() {
            return Err(format!("encoder training diverged at step {step}"));
        }
        let p = step as f64 / tc.steps.max(1) as f64;
        let lr = tc.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()));
        ae = optim.step(lr, ae, grads);
        acc.0 += f64::from(lv);
        acc.1 += 1;
        progress(step + 1, lv);
        if (step + 1) % every == 0 || step + 1 == tc.steps {
            curve.push((step + 1, (acc.0 / acc.1 as f64) as f32));
            acc = (0.0, 0);
        }
    }
    let ae = ae.valid();
    let eval = val.unwrap_or(train);
    let recon = recon_mse(&ae.enc, &ae.dec, eval);
    let base = mean_token_mse(train, eval);
    Ok(TrainedEncoder { cfg, encoder: ae.enc, curve, recon_mse: recon, mean_token_mse: base })
}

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
            &Device::flex(),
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

    /// Load and validate a checkpoint folder.
    pub fn load(dir: &Path) -> Result<Self, CheckpointError> {
        let ck = checkpoint::load::<EncoderConfig>(dir, KIND)?;
        ck.config
            .validate()
            .map_err(|message| CheckpointError::Config { path: dir.join(checkpoint::CONFIG_FILE), message })?;
        let fresh = RlTokenEncoder::skeleton(&ck.config, &Device::flex());
        let model = checkpoint::load_module(fresh, &ck.tensors, &ck.weights_path)?;
        Ok(Self::new(ck.config, model))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vla::ActionHead;

    fn setup(image_only: bool, steps: usize) -> (Vla, TrainedEncoder, PrefixCache) {
        setup_sharded(image_only, steps, 1)
    }

    fn setup_sharded(image_only: bool, steps: usize, grad_shards: usize) -> (Vla, TrainedEncoder, PrefixCache) {
        let (t, demos) = crate::vla::tests::tiny_vla(ActionHead::Regression, 40, 11);
        let cfg = EncoderConfig {
            n_heads: 2,
            d_ff: 32,
            layers: 1,
            decoder_layers: 1,
            ..EncoderConfig::for_vla(&t.vla, image_only, 16)
        };
        let cache = prefix_cache(&t.vla, &cfg, &demos, 96);
        let tc = EncoderTrainConfig { steps, batch_size: 32, lr: 3e-3, seed: 2, grad_shards };
        let enc = train_encoder(cfg, &cache, None, &tc, |_, _| {}).unwrap();
        (t.vla, enc, cache)
    }

    #[test]
    fn sharded_steps_see_the_whole_batch_and_replay_bitwise() {
        // The first step's loss is the batch mean whatever the split: a part left out or normalized by its own
        // size would change it.
        let (_, one, _) = setup_sharded(false, 1, 1);
        let (_, three, _) = setup_sharded(false, 1, 3);
        let (a, b) = (one.curve[0].1, three.curve[0].1);
        assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "first-step loss {a} unsharded vs {b} in 3 shards");
        let (_, x, _) = setup_sharded(false, 50, 2);
        let (_, y, _) = setup_sharded(false, 50, 2);
        assert_eq!(x.recon_mse.to_bits(), y.recon_mse.to_bits());
        assert!(x.curve.last().unwrap().1 < x.curve[0].1, "sharded training did not lower the loss: {:?}", x.curve);
    }

    #[test]
    fn reconstruction_beats_the_mean_token_predictor() {
        let (_, enc, _) = setup(false, 500);
        assert!(
            enc.recon_mse < 0.8 * enc.mean_token_mse,
            "recon {} vs mean-token {}",
            enc.recon_mse,
            enc.mean_token_mse
        );
    }

    #[test]
    fn image_only_drops_language_tokens_and_the_isolated_state_token() {
        // The generalist isolates its state token, so the encoder reads neither it nor (image-only) language.
        let (vla, enc, cache) = setup(true, 2);
        assert!(vla.isolates_state());
        assert_eq!(cache.len, vla.cfg.prefix_len() - vla.cfg.max_lang_tokens - 1);
        let idx = enc.cfg.input_indices();
        assert!(idx.iter().all(|i| !vla.cfg.lang_range().contains(i)));
        assert!(!idx.contains(&vla.cfg.state_index()), "the isolated state token is not read");
        assert_eq!(idx.len(), vla.cfg.image_tokens());
    }

    #[test]
    fn save_load_gives_identical_latents_and_checks_the_vla() {
        let (vla, enc, cache) = setup(false, 3);
        let frozen = FrozenEncoder::new(enc.cfg.clone(), enc.encoder);
        let dir = tempfile::tempdir().unwrap();
        frozen.save(&dir.path().join("encoder")).unwrap();
        let back = FrozenEncoder::load(&dir.path().join("encoder")).unwrap();
        assert!(back.cfg.check_vla(&vla).is_ok());
        let device = Device::flex();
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
