//! Stage 2's training: E_φ and its decoder on cached prefix tokens, reconstruction loss ([`train_encoder`]).

use super::config::EncoderConfig;
use super::data::{PrefixCache, TokenKind, mean_token_errors};
use super::model::{AutoEncoder, RlTokenDecoder, RlTokenEncoder};
use crate::Error;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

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
    /// Weight of the keypoint tokens' squared error in the reconstruction loss, relative to every other token's 1
    /// (the loss is renormalized so its weights average 1). 1, the paper's plain MSE, is the default and trains
    /// bit for bit as before the option existed; more asks z_t to carry the prefix's sub-pixel item positions,
    /// which the specialist's grasp needs (BENCHMARKS.md "The privileged-pose upper bound").
    #[serde(default = "one")]
    pub keypoint_weight: f32,
}

fn one() -> f32 {
    1.0
}

/// Held-out reconstruction error of one kind of prefix token.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KindRecon {
    /// The kind.
    pub kind: TokenKind,
    /// Positions of that kind the encoder reads.
    pub positions: usize,
    /// The decoder's MSE over them.
    pub recon_mse: f32,
    /// The mean-token predictor's MSE over them.
    pub mean_token_mse: f32,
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
    /// The same two errors by kind of token, for the kinds the encoder reads.
    pub recon_by_kind: Vec<KindRecon>,
}

/// The decoder's MSE on `c`, and its squared error per position summed over frames and channels.
fn recon_mse(enc: &RlTokenEncoder, dec: &RlTokenDecoder, c: &PrefixCache) -> (f32, Vec<f64>) {
    let device = enc.device();
    let w = c.len * c.dim;
    let mut se = 0f64;
    let mut per_position = vec![0f64; c.len];
    for start in (0..c.n).step_by(128) {
        let b = (c.n - start).min(128);
        let x = Tensor::<3>::from_data(
            TensorData::new(c.data[start * w..(start + b) * w].to_vec(), [b, c.len, c.dim]),
            &device,
        );
        let r = dec.forward(enc.forward(x.clone()));
        let sq = (r - x).square();
        let pos = sq.clone().sum_dim(2).sum_dim(0).into_data().convert::<f32>().try_into_vec::<f32>();
        for (acc, v) in per_position.iter_mut().zip(pos.unwrap_or_default()) {
            *acc += f64::from(v);
        }
        se += f64::from(sq.sum().into_scalar::<f32>());
    }
    ((se / (c.n * w).max(1) as f64) as f32, per_position)
}

/// Group per-position squared errors (decoder's and mean token's) into per-kind MSEs, in [`TokenKind::ALL`]'s order.
fn by_kind(c: &PrefixCache, recon: &[f64], base: &[f64]) -> Vec<KindRecon> {
    TokenKind::ALL
        .iter()
        .filter_map(|&kind| {
            let idx: Vec<usize> = (0..c.kinds.len()).filter(|&i| c.kinds[i] == kind).collect();
            let count = (idx.len() * c.n * c.dim).max(1) as f64;
            (!idx.is_empty()).then(|| KindRecon {
                kind,
                positions: idx.len(),
                recon_mse: (idx.iter().map(|&i| recon[i]).sum::<f64>() / count) as f32,
                mean_token_mse: (idx.iter().map(|&i| base[i]).sum::<f64>() / count) as f32,
            })
        })
        .collect()
}

/// Per-position loss weights `[L_in]` averaging 1, or `None` for the plain MSE (every weight 1, which keeps the
/// loss the exact expression it was before weights existed).
fn position_weights(c: &PrefixCache, keypoint_weight: f32) -> Option<Vec<f32>> {
    if keypoint_weight == 1.0 || !c.kinds.contains(&TokenKind::Keypoint) {
        return None;
    }
    let raw: Vec<f32> =
        c.kinds.iter().map(|&k| if k == TokenKind::Keypoint { keypoint_weight } else { 1.0 }).collect();
    let mean = raw.iter().sum::<f32>() / raw.len() as f32;
    Some(raw.iter().map(|v| v / mean).collect())
}

/// Train E_φ and its decoder on cached prefix tokens, with autodiff enabled on `device`; returns the frozen
/// encoder and the reconstruction error on `val` (or `train`) next to the mean-token baseline.
pub fn train_encoder(
    cfg: EncoderConfig,
    train: &PrefixCache,
    val: Option<&PrefixCache>,
    tc: &EncoderTrainConfig,
    device: &Device,
    mut progress: impl FnMut(usize, f32),
) -> Result<TrainedEncoder, Error> {
    cfg.validate()?;
    let l_in = cfg.input_indices().len();
    if train.n == 0 || train.len != l_in || train.dim != cfg.d_prefix {
        return Err(Error::Mismatch(format!(
            "prefix cache is {}×{}×{}, the encoder expects N≥1 × {l_in} × {}",
            train.n, train.len, train.dim, cfg.d_prefix
        )));
    }
    if tc.steps == 0 || tc.batch_size == 0 {
        return Err(Error::config("steps", "steps and batch_size must be ≥ 1"));
    }
    if !(tc.keypoint_weight.is_finite() && tc.keypoint_weight > 0.0) {
        return Err(Error::config(
            "keypoint_weight",
            format!("`keypoint_weight` must be finite and > 0, got {}", tc.keypoint_weight),
        ));
    }
    if train.kinds.len() != l_in {
        return Err(Error::Mismatch(format!(
            "prefix cache names {} token kinds for {l_in} positions",
            train.kinds.len()
        )));
    }
    let device = device.clone().autodiff();
    let weights = position_weights(train, tc.keypoint_weight);
    let weighted = |sq: Tensor<3>| match &weights {
        Some(w) => sq * Tensor::<3>::from_data(TensorData::new(w.clone(), [1, l_in, 1]), &device),
        None => sq,
    };
    let mut ae = AutoEncoder {
        enc: RlTokenEncoder::new(&cfg, tc.seed, &device),
        dec: RlTokenDecoder::new(&cfg, tc.seed ^ 0xdec0, &device),
    };
    let mut optim = crate::kernels::adam::adam(
        crate::kernels::adam::DEFAULT_EPSILON,
        Some(burn::grad_clipping::GradientClippingConfig::Norm(1.0)),
    );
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
            let loss = weighted((r - x).square()).mean();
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
                weighted((r - x).square()).sum().div_scalar(whole)
            })?
        };
        if !lv.is_finite() {
            return Err(Error::Diverged { what: "encoder training", step, loss: lv });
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
    let (recon, recon_se) = recon_mse(&ae.enc, &ae.dec, eval);
    let (base, base_se) = mean_token_errors(train, eval);
    let recon_by_kind = by_kind(eval, &recon_se, &base_se);
    Ok(TrainedEncoder { cfg, encoder: ae.enc, curve, recon_mse: recon, mean_token_mse: base, recon_by_kind })
}

#[cfg(test)]
mod tests {
    use super::super::tests::{setup, setup_sharded, setup_weighted};
    use super::*;

    #[test]
    fn per_kind_errors_average_to_the_total_and_name_what_the_encoder_reads() {
        let (vla, enc, cache) = setup(false, 20);
        let kinds: Vec<TokenKind> = enc.recon_by_kind.iter().map(|k| k.kind).collect();
        // The tiny generalist isolates its state token, so the encoder reads patches, keypoints and language.
        assert_eq!(kinds, [TokenKind::Patch, TokenKind::Keypoint, TokenKind::Language]);
        let count = |k| enc.recon_by_kind.iter().find(|r| r.kind == k).map_or(0, |r| r.positions);
        assert_eq!(count(TokenKind::Patch), vla.cfg.patch_tokens());
        assert_eq!(count(TokenKind::Keypoint), vla.cfg.cameras.len() * vla.cfg.keypoints);
        assert_eq!(count(TokenKind::Language), vla.cfg.max_lang_tokens);
        let mean = |f: fn(&KindRecon) -> f32| {
            enc.recon_by_kind.iter().map(|r| f64::from(f(r)) * r.positions as f64).sum::<f64>() / cache.len as f64
        };
        let (recon, base) = (mean(|r| r.recon_mse), mean(|r| r.mean_token_mse));
        assert!((recon - f64::from(enc.recon_mse)).abs() < 1e-4 * recon, "{recon} vs {}", enc.recon_mse);
        assert!((base - f64::from(enc.mean_token_mse)).abs() < 1e-4 * base, "{base} vs {}", enc.mean_token_mse);
    }

    #[test]
    fn keypoint_weights_average_one_and_weight_one_is_the_plain_loss() {
        let (_, _, cache) = setup(false, 1);
        assert!(position_weights(&cache, 1.0).is_none(), "weight 1 must keep the unweighted expression");
        let w = position_weights(&cache, 4.0).unwrap();
        assert!((w.iter().sum::<f32>() / w.len() as f32 - 1.0).abs() < 1e-5);
        let kp = cache.kinds.iter().position(|&k| k == TokenKind::Keypoint).unwrap();
        let patch = cache.kinds.iter().position(|&k| k == TokenKind::Patch).unwrap();
        assert!((w[kp] / w[patch] - 4.0).abs() < 1e-5, "keypoint {} vs patch {}", w[kp], w[patch]);
    }

    #[test]
    fn a_keypoint_weight_trades_other_tokens_for_the_keypoints() {
        let kp = |e: &TrainedEncoder| {
            let r = e.recon_by_kind.iter().find(|r| r.kind == TokenKind::Keypoint).unwrap();
            r.recon_mse / r.mean_token_mse
        };
        let (_, plain, _) = setup_weighted(false, 300, 1, 1.0);
        let (_, heavy, _) = setup_weighted(false, 300, 1, 16.0);
        assert!(
            kp(&heavy) < kp(&plain),
            "keypoint error ratio {} with weight 16 vs {} with 1",
            kp(&heavy),
            kp(&plain)
        );
    }

    #[test]
    fn a_keypoint_weight_that_is_not_positive_is_refused_by_name() {
        let (vla, _, cache) = setup(false, 1);
        let cfg = EncoderConfig::for_vla(&vla, false, 16);
        for w in [0.0, -1.0, f32::NAN] {
            let tc = EncoderTrainConfig {
                steps: 1,
                batch_size: 4,
                lr: 1e-3,
                seed: 1,
                grad_shards: 1,
                keypoint_weight: w,
            };
            let e = train_encoder(cfg.clone(), &cache, None, &tc, &crate::default_device(), |_, _| {}).unwrap_err();
            assert!(e.to_string().contains("keypoint_weight"), "{e}");
        }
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
}
