//! Stage 1's behaviour cloning: the loss, the optimizer loop ([`train_vla`]) and gradient sharding.

use super::config::{ActionHead, VlaConfig};
use super::data::{DemoSet, PrefixInput, make_batch};
use super::inference::Vla;
use super::model::{VlaModel, time_features};
use crate::Error;
use crate::tokenizer::Tokenizer;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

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

/// Loss of one batch: masked, horizon-weighted MSE of the regression chunk or of the flow velocity (`mask`
/// holds [`horizon_weight`](super::horizon_weight) for real steps and 0 past the episode end).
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
    // `actions` and `mask` are moved into their tensors (one batch of B·H·d_a floats is not copied per step).
    let mask_t = Tensor::<3>::from_data(TensorData::new(mask, [b, h, 1]), device);
    let (pred, target) = match cfg.head {
        ActionHead::Regression => {
            let x = Tensor::<3>::zeros([b, h, da], device);
            let time = Tensor::<2>::zeros([b, cfg.d_model], device);
            (model.expert(prefix, x, time), Tensor::<3>::from_data(TensorData::new(actions, [b, h, da]), device))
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

/// Train the generalist by behaviour cloning on `demos`, with autodiff enabled on `device`. `val` (held-out
/// episodes) is evaluated at every curve point. `progress(step, loss)` is called after every optimizer step (for
/// a progress bar).
pub fn train_vla(
    arch: VlaConfig,
    tokenizer: Tokenizer,
    demos: &DemoSet,
    val: Option<&DemoSet>,
    tc: &VlaTrainConfig,
    device: &Device,
    progress: impl FnMut(usize, f32),
) -> Result<TrainedVla, Error> {
    train_vla_from(arch, tokenizer, None, demos, val, tc, device, progress)
}

/// [`train_vla`] continuing from `init`'s weights (a fresh optimizer and learning-rate schedule): the DAgger
/// rounds of stage 1 fine-tune the previous round's generalist on the aggregated data.
#[allow(clippy::too_many_arguments)]
pub fn train_vla_from(
    arch: VlaConfig,
    tokenizer: Tokenizer,
    init: Option<&VlaModel>,
    demos: &DemoSet,
    val: Option<&DemoSet>,
    tc: &VlaTrainConfig,
    device: &Device,
    mut progress: impl FnMut(usize, f32),
) -> Result<TrainedVla, Error> {
    arch.validate()?;
    tokenizer.validate()?;
    if tokenizer.vocab_size() != arch.vocab_size || tokenizer.max_len() != arch.max_lang_tokens {
        return Err(Error::Mismatch("tokenizer does not match `vocab_size` / `max_lang_tokens`".into()));
    }
    let total = demos.num_frames();
    if total == 0 || tc.batch_size == 0 || tc.steps == 0 {
        return Err(Error::config(
            "batch_size",
            "need at least one demonstration frame, batch_size ≥ 1 and steps ≥ 1",
        ));
    }
    if demos.cameras != arch.cameras || demos.image_size != arch.image_size {
        return Err(Error::Mismatch("demonstrations were prepared for another camera layout or image size".into()));
    }
    let device = device.clone().autodiff();
    let mut model = VlaModel::new(&arch, tc.seed, &device);
    if let Some(init) = init {
        model = model.load_record(init.clone().into_record());
    }
    let mut optim = crate::kernels::adam::adam(
        crate::kernels::adam::DEFAULT_EPSILON,
        Some(burn::grad_clipping::GradientClippingConfig::Norm(1.0)),
    );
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
            sharded_gradients(&model, &arch, &tokenizer, demos, &samples, tc.grad_shards, &mut rng, &device)?
        };
        if !lv.is_finite() {
            return Err(Error::Diverged { what: "training", step, loss: lv });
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
#[allow(clippy::too_many_arguments)]
fn sharded_gradients(
    model: &VlaModel,
    cfg: &VlaConfig,
    tok: &Tokenizer,
    demos: &DemoSet,
    samples: &[(usize, usize)],
    shards: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Result<(f32, GradientsParams), Error> {
    let parts: Vec<_> = crate::shard::split(samples, shards)
        .map(|part| (make_batch(cfg, tok, demos, part), ChaCha8Rng::seed_from_u64(rng.random())))
        .collect();
    let weight: f32 = parts.iter().map(|((_, _, m), _)| m.iter().sum::<f32>()).sum();
    let denom = loss_denominator(weight, cfg.action_dim);
    crate::shard::sharded_backward(model, parts, |copy, ((input, actions, mask), mut part_rng)| {
        batch_loss_over(copy, cfg, &input, actions, mask, &mut part_rng, device, denom)
    })
}

/// Mean loss over (up to 512 seeded) frames of `demos` (inference backend, flow noise seeded).
pub fn eval_loss(model: &VlaModel, cfg: &VlaConfig, tok: &Tokenizer, demos: &DemoSet, seed: u64) -> f32 {
    let device = model.device();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint;
    use crate::vla::tests::{synthetic_demos, tiny_vla, tiny_vla_sharded};
    use crate::vla::{Profile, config_for};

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
        let device = crate::default_device().autodiff();
        let model = VlaModel::new(&cfg, 5, &device);
        // Ends of episodes included, so the shards' horizon masks differ.
        let samples: Vec<(usize, usize)> = (0..7).map(|i| (i % 8, (5 * i) % 12)).collect();
        let (input, actions, mask) = make_batch(&cfg, &tok, &demos, &samples);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let loss = batch_loss(&model, &cfg, &input, actions, mask, &mut rng, &device);
        let whole_loss = loss.clone().into_scalar::<f32>();
        let whole = GradientsParams::from_grads(loss.backward(), &model);
        let (shard_loss, sharded) =
            sharded_gradients(&model, &cfg, &tok, &demos, &samples, 3, &mut rng, &device).unwrap();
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
    fn training_is_bitwise_deterministic() {
        let (a, _) = tiny_vla(ActionHead::Flow { steps: 3 }, 5, 7);
        let (b, _) = tiny_vla(ActionHead::Flow { steps: 3 }, 5, 7);
        assert_eq!(checkpoint::module_to_tensors(&a.vla.model), checkpoint::module_to_tensors(&b.vla.model));
        assert_eq!(a.curve, b.curve);
    }

    #[test]
    fn grouped_action_queries_decode_the_whole_chunk_in_order_and_learn() {
        let demos = synthetic_demos(8, 12, 16, 4);
        let tok = Tokenizer::build(demos.tasks(), None);
        let mut cfg = config_for(&demos, &tok, Profile::Tiny, ActionHead::Regression, 4);
        cfg.actions_per_query = 2;
        let tc = VlaTrainConfig { steps: 400, batch_size: 16, lr: 3e-3, seed: 4, grad_shards: 1 };
        let t = train_vla(cfg, tok, &demos, None, &tc, &crate::default_device(), |_, _| {}).unwrap();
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
        let back = Vla::load(&dir.path().join("vla"), &crate::default_device()).unwrap();
        assert_eq!(back.cfg.actions_per_query, 2);
        let b = back.decode(back.prefix_tokens(&back.prefix_input(&f.images, &ep.task, &f.state)), 0);
        assert_eq!(a, b);
    }
}
