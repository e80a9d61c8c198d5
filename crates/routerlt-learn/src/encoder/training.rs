//! Stage 2's training: E_φ and its decoder on cached prefix tokens, reconstruction loss ([`train_encoder`]).

use super::config::EncoderConfig;
use super::data::{PrefixCache, mean_token_mse};
use super::model::{AutoEncoder, RlTokenDecoder, RlTokenEncoder};
use crate::Error;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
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
    let device = enc.device();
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
    let device = device.clone().autodiff();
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
    let recon = recon_mse(&ae.enc, &ae.dec, eval);
    let base = mean_token_mse(train, eval);
    Ok(TrainedEncoder { cfg, encoder: ae.enc, curve, recon_mse: recon, mean_token_mse: base })
}

#[cfg(test)]
mod tests {
    use super::super::tests::{setup, setup_sharded};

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
