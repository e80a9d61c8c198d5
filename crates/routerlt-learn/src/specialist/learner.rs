//! The chunked actor–critic learner of one specialist: TD updates of the twin critics, the RLT actor loss,
//! Polyak targets, and the full training state (for `--resume`).
//!
//! Critic target (DESIGN §4): `y = Σ_{i<L} γ^i r_{t+i} + γ^L (1 − done) min_j Q̄_j(s', a')` with
//! `a' ~ π(· | s', ã')` drawn from the *current* actor (fixed-σ noise, clipped), evaluated by the
//! Polyak-averaged target critics. Actor loss (paper eq. 2):
//! `−λ_Q(n)·Q_1(s, â) + λ_ref(n)/(C·d_a)·‖â − ã‖² + λ_Δ·L_Δ(â)`, with `â = μ(s, m ⊙ ã)` where the reference
//! input is zeroed with probability p_drop (m = 0) but the deviation penalty uses the true ã.

use super::config::SpecialistConfig;
use super::nets::{Actor, TwinCritic, polyak_update};
use crate::Error;
use crate::kernels::adam::adam;
use crate::replay::Batch;
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Losses and values of one [`Learner::update`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Mean squared TD error of Q_1 plus that of Q_2.
    pub critic_loss: f32,
    /// Mean Q_1(s, a) on the batch.
    pub q_mean: f32,
    /// The actor loss, when this update also stepped the actor.
    pub actor_loss: Option<f32>,
    /// λ_Q(n) used by that actor step.
    pub lambda_q: f32,
    /// λ_ref(n) used by that actor step.
    pub lambda_ref: f32,
    /// Mean Q_1(s, â) of the actor's chunk, when the actor stepped (the return term before λ_Q).
    pub actor_q: Option<f32>,
    /// ‖â − ã‖² / (C·d_a) against the true reference, when the actor stepped (the deviation before λ_ref).
    pub actor_deviation: Option<f32>,
    /// L_Δ(â) over the configured components, when the actor stepped (before λ_Δ).
    pub actor_smoothness: Option<f32>,
}

/// Counters that make a resumed run continue exactly.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LearnerCounters {
    /// Critic updates done.
    pub critic_updates: u64,
    /// n, actor updates done (the schedule step).
    pub actor_updates: u64,
}

/// The actor, the twin critics, their targets and optimisers, and the learner's RNG.
pub struct Learner {
    cfg: SpecialistConfig,
    device: Device,
    plain: Device,
    actor: Actor,
    critic: TwinCritic,
    target: TwinCritic,
    actor_opt: ModuleOptimizer,
    critic_opt: ModuleOptimizer,
    counters: LearnerCounters,
    rng: ChaCha8Rng,
    /// Cached inference copy of the actor (no autodiff), refreshed after each actor step.
    actor_eval: Option<Actor>,
    /// Cached inference copy of the critics for re-ranking (`select_candidates`), refreshed after each critic step.
    critic_eval: Option<TwinCritic>,
    /// The fixed re-ranking candidates under `select_candidates` (drawn once: the config never changes).
    select: Option<super::select::CriticSelect>,
    /// Fraction of the online budget spent, set by the trainer; [`super::Schedule::Progress`] reads it.
    progress: f32,
}

fn tensor2(data: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(data.to_vec(), [rows, cols]), device)
}

fn to_vec(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap_or_default()
}

impl Learner {
    /// A freshly initialised learner (weights from `cfg.seed`) on `device`: the networks train with autodiff
    /// enabled on it, and the inference copy of the actor that acts runs on it without autodiff.
    pub fn new(cfg: SpecialistConfig, device: &Device) -> Result<Self, Error> {
        cfg.validate()?;
        let plain = device.clone().without_autodiff();
        let device = plain.clone().autodiff();
        let mut init = ChaCha8Rng::seed_from_u64(cfg.seed);
        let actor = Actor::new(&cfg, &mut init, &device);
        let critic = TwinCritic::new(&cfg, &mut init, &device);
        let target = critic.valid();
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_1ea2_0000_0001);
        Ok(Self {
            device,
            plain,
            actor,
            critic,
            target,
            actor_opt: adam(1e-8, None),
            critic_opt: adam(1e-8, None),
            counters: LearnerCounters::default(),
            rng,
            actor_eval: None,
            critic_eval: None,
            select: super::select::CriticSelect::of(&cfg),
            progress: 0.0,
            cfg,
        })
    }

    /// Set the fraction of the online budget spent (in [0, 1]) that progress schedules read. The trainer sets it
    /// before every episode from its own counters, so a resumed run sets the same values.
    pub fn set_progress(&mut self, fraction: f32) {
        self.progress = fraction.clamp(0.0, 1.0);
    }

    /// λ_Q and λ_ref at the current actor step and budget fraction.
    pub fn lambdas(&self) -> (f32, f32) {
        let n = self.counters.actor_updates;
        (self.cfg.lambda_q.at_point(n, self.progress), self.cfg.lambda_ref.at_point(n, self.progress))
    }

    /// The configuration.
    pub fn config(&self) -> &SpecialistConfig {
        &self.cfg
    }

    /// Update counters.
    pub fn counters(&self) -> LearnerCounters {
        self.counters
    }

    fn eval_actor(&mut self) -> &Actor {
        if self.actor_eval.is_none() {
            self.actor_eval = Some(self.actor.valid());
        }
        self.actor_eval.as_ref().expect("just set")
    }

    /// One critic update on `batch`, followed by an actor update every `critic_updates_per_actor` critic
    /// updates, and a Polyak step of the target critics.
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        let (b, ds, dc) = (batch.size, self.cfg.state_dim(), self.cfg.chunk_dim());
        let mut stats = UpdateStats::default();
        if b == 0 {
            return stats;
        }
        // ---- TD target on the plain device (no graph).
        let clip = self.cfg.target_noise_clip;
        let std = self.cfg.action_std;
        let noise: Vec<f32> =
            (0..b * dc).map(|_| (self.rng.sample::<f32, _>(StandardNormal) * std).clamp(-clip, clip)).collect();
        let plain = self.plain.clone();
        let s_next = tensor2(&batch.next_state, b, ds, &plain);
        let ref_next = tensor2(&batch.next_reference, b, dc, &plain);
        let residual = self.cfg.residual_bound.map(|rb| (rb, ref_next.clone()));
        let a_next = self.eval_actor().mean(s_next.clone(), ref_next, residual);
        let a_next = a_next.add(tensor2(&noise, b, dc, &plain)).clamp(-1.0, 1.0);
        let (tq1, tq2) = self.target.forward(s_next, a_next);
        let q_next = to_vec(tq1.min_pair(tq2));
        let y: Vec<f32> = (0..b)
            .map(|i| {
                let y = batch.reward_sum[i] + batch.bootstrap[i] * q_next[i];
                self.cfg.target_clip.map_or(y, |[lo, hi]| y.clamp(lo, hi))
            })
            .collect();

        // ---- Critic step.
        let dev = self.device.clone();
        let s = tensor2(&batch.state, b, ds, &dev);
        let a = tensor2(&batch.action, b, dc, &dev);
        let y = tensor2(&y, b, 1, &dev);
        let (q1, q2) = self.critic.forward(s.clone(), a);
        stats.q_mean = to_vec(q1.clone().detach().mean().reshape([1, 1]))[0];
        let loss = q1.sub(y.clone()).square().mean().add(q2.sub(y).square().mean());
        stats.critic_loss = loss.clone().into_data().try_to_vec::<f32>().unwrap_or_default()[0];
        let grads = GradientsParams::from_grads(loss.backward(), &self.critic);
        self.critic = self.critic_opt.step(self.cfg.critic_lr, self.critic.clone(), grads);
        self.critic_eval = None;
        self.counters.critic_updates += 1;

        // ---- Actor step.
        if self.counters.critic_updates.is_multiple_of(u64::from(self.cfg.critic_updates_per_actor)) {
            stats.actor_loss = Some(self.actor_step(batch, &s, &mut stats));
        }
        // ---- Target critics.
        let online = self.critic.valid();
        self.target = polyak_update(self.target.clone(), &online, self.cfg.tau);
        stats
    }

    fn actor_step(&mut self, batch: &Batch, s: &Tensor<2>, stats: &mut UpdateStats) -> f32 {
        let (c, da) = (self.cfg.chunk_len, self.cfg.action_dim);
        let dc = c * da;
        // Under `actor_offline_only` the actor's rows are the offline ones (all rows when there are none, or only
        // those); the default path below is untouched.
        let rows: Option<Vec<usize>> = self.cfg.actor_offline_only.then(|| {
            (0..batch.size).filter(|&i| batch.offline.get(i).copied().unwrap_or(false)).collect::<Vec<_>>()
        });
        let sub;
        let (batch, s) = match rows {
            Some(r) if !r.is_empty() && r.len() < batch.size => {
                let ds = self.cfg.state_dim();
                let pick =
                    |v: &[f32], w: usize| r.iter().flat_map(|&i| v[i * w..(i + 1) * w].iter().copied()).collect();
                sub = Batch {
                    size: r.len(),
                    state: pick(&batch.state, ds),
                    reference: pick(&batch.reference, dc),
                    ..Batch::default()
                };
                (&sub, tensor2(&sub.state, sub.size, ds, &self.device))
            }
            _ => (batch, s.clone()),
        };
        let b = batch.size;
        let (lq, lr) = self.lambdas();
        stats.lambda_q = lq;
        stats.lambda_ref = lr;
        let p_drop = self.cfg.ref_dropout;
        // Zero the reference input of whole samples with probability p_drop.
        let mut ref_in = batch.reference.clone();
        for row in ref_in.chunks_mut(dc) {
            if self.rng.random::<f32>() < p_drop {
                row.fill(0.0);
            }
        }
        let dev = self.device.clone();
        let ref_true = tensor2(&batch.reference, b, dc, &dev);
        let residual = self.cfg.residual_bound.map(|rb| (rb, ref_true.clone()));
        let a_hat = self.actor.mean(s.clone(), tensor2(&ref_in, b, dc, &dev), residual);
        let loss = actor_loss(&self.cfg, &self.critic, s, a_hat, ref_true, lq, lr, stats);
        let value = scalar(loss.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &self.actor);
        self.actor = self.actor_opt.step(self.cfg.actor_lr, self.actor.clone(), grads);
        self.actor_eval = None;
        self.counters.actor_updates += 1;
        value
    }

    /// The deterministic action chunk μ(s, ã) in env units (C·d_a values). `reference` is ã in env units.
    pub fn act_mean(&mut self, state: &[f32], reference: &[f32]) -> Vec<f32> {
        let cfg = self.cfg.clone();
        let plain = self.plain.clone();
        let mu = self.mean_normalised(state, reference, &cfg, &plain);
        denormalise_chunk(&mu, &cfg)
    }

    /// The chunk the deployed specialist executes, env units: μ(s, ã), or under `select_candidates` the
    /// critics' choice among μ, ã and the fixed perturbations ([`super::select::CriticSelect`]) — what validation
    /// scores, so checkpoint choice sees the deployed behaviour.
    pub fn act_deployed(&mut self, state: &[f32], reference: &[f32]) -> Vec<f32> {
        let cfg = self.cfg.clone();
        let plain = self.plain.clone();
        let r = normalise_chunk(reference, &cfg);
        let mu = self.mean_of(state, &r, &cfg, &plain);
        let Some(select) = &self.select else { return denormalise_chunk(&mu, &cfg) };
        // Disjoint fields: the cached critics are filled in place while the candidates are borrowed.
        let critic = self.critic_eval.get_or_insert_with(|| self.critic.valid());
        let chosen = select.choose(critic, &plain, state, &mu, &r);
        denormalise_chunk(&chosen, &cfg)
    }

    fn eval_critic(&mut self) -> &TwinCritic {
        if self.critic_eval.is_none() {
            self.critic_eval = Some(self.critic.valid());
        }
        self.critic_eval.as_ref().expect("just set")
    }

    /// The inference copy of the critics (deployed beside the actor under `select_candidates`).
    pub fn critic_snapshot(&mut self) -> TwinCritic {
        self.eval_critic().clone()
    }

    /// A chunk sampled from π(· | s, ã) = N(μ, σ²) (clipped to the bounds), env units, noise from `rng`.
    pub fn act_sample(&mut self, state: &[f32], reference: &[f32], rng: &mut ChaCha8Rng) -> Vec<f32> {
        let cfg = self.cfg.clone();
        let plain = self.plain.clone();
        let mut mu = self.mean_normalised(state, reference, &cfg, &plain);
        for (i, m) in mu.iter_mut().enumerate() {
            let std = cfg.exploration_std(i % cfg.action_dim);
            *m = (*m + rng.sample::<f32, _>(StandardNormal) * std).clamp(-1.0, 1.0);
        }
        denormalise_chunk(&mu, &cfg)
    }

    /// μ(s, ã) in normalized units for one state; `reference` in env units.
    fn mean_normalised(
        &mut self,
        state: &[f32],
        reference: &[f32],
        cfg: &SpecialistConfig,
        plain: &Device,
    ) -> Vec<f32> {
        self.mean_of(state, &normalise_chunk(reference, cfg), cfg, plain)
    }

    /// μ(s, ã) in normalized units for one state; `reference` already normalized.
    fn mean_of(&mut self, state: &[f32], reference: &[f32], cfg: &SpecialistConfig, plain: &Device) -> Vec<f32> {
        let r = tensor2(reference, 1, cfg.chunk_dim(), plain);
        let residual = cfg.residual_bound.map(|b| (b, r.clone()));
        to_vec(self.eval_actor().mean(tensor2(state, 1, cfg.state_dim(), plain), r, residual))
    }

    /// The inference copy of the actor (for deployment as a [`super::RlSpecialist`]).
    pub fn actor_snapshot(&mut self) -> Actor {
        self.eval_actor().clone()
    }

    /// Write the full training state (networks, targets, optimisers, counters, RNG) into `dir`, each file
    /// atomically.
    pub fn save_state(&self, dir: &Path) -> Result<(), Error> {
        let err = |p: &Path, e: String| Error::file(p, e);
        std::fs::create_dir_all(dir).map_err(|e| err(dir, e.to_string()))?;
        let write = |name: &str, bytes: &[u8]| {
            let p = dir.join(name);
            super::atomic_write(&p, bytes).map_err(|e| err(&p, e.to_string()))
        };
        let rec = |m: ModuleRecord| m.into_bytes().map(|b| b.to_vec()).map_err(|e| format!("{e:?}"));
        write("actor.bpk", &rec(self.actor.clone().into_record()).map_err(|e| err(&dir.join("actor.bpk"), e))?)?;
        write("critic.bpk", &rec(self.critic.clone().into_record()).map_err(|e| err(&dir.join("critic.bpk"), e))?)?;
        write("target.bpk", &rec(self.target.clone().into_record()).map_err(|e| err(&dir.join("target.bpk"), e))?)?;
        let opt = |o: &ModuleOptimizer, name: &str| {
            o.into_bytes().map(|b| b.to_vec()).map_err(|e| err(&dir.join(name), format!("{e:?}")))
        };
        write("actor_opt.bpk", &opt(&self.actor_opt, "actor_opt.bpk")?)?;
        write("critic_opt.bpk", &opt(&self.critic_opt, "critic_opt.bpk")?)?;
        let meta = serde_json::json!({
            "config": self.cfg,
            "counters": self.counters,
            "rng": RngState::of(&self.rng),
        });
        write("learner.json", serde_json::to_string_pretty(&meta).map_err(|e| err(dir, e.to_string()))?.as_bytes())
    }

    /// Restore a state written by [`Self::save_state`] onto `device`. The stored config must equal `cfg`.
    pub fn load_state(cfg: SpecialistConfig, dir: &Path, device: &Device) -> Result<Self, Error> {
        let err = |p: &Path, e: String| Error::file(p, e);
        let mut me = Self::new(cfg, device).map_err(|e| err(dir, e.to_string()))?;
        let read = |name: &str| {
            let p = dir.join(name);
            std::fs::read(&p).map_err(|e| err(&p, e.to_string()))
        };
        let meta_path = dir.join("learner.json");
        let meta: serde_json::Value =
            serde_json::from_slice(&read("learner.json")?).map_err(|e| err(&meta_path, e.to_string()))?;
        let stored: SpecialistConfig = serde_json::from_value(meta["config"].clone())
            .map_err(|e| err(&meta_path, format!("field `config`: {e}")))?;
        if stored != me.cfg {
            return Err(err(&meta_path, "the stored specialist config differs from the requested one".into()));
        }
        me.counters = serde_json::from_value(meta["counters"].clone())
            .map_err(|e| err(&meta_path, format!("field `counters`: {e}")))?;
        let rng: RngState = serde_json::from_value(meta["rng"].clone())
            .map_err(|e| err(&meta_path, format!("field `rng`: {e}")))?;
        me.rng = rng.restore();
        let record = |name: &str| {
            ModuleRecord::from_bytes(Bytes::from_bytes_vec(read(name)?))
                .map_err(|e| err(&dir.join(name), format!("{e:?}")))
        };
        me.actor = me
            .actor
            .try_load_record(record("actor.bpk")?)
            .map_err(|e| err(&dir.join("actor.bpk"), format!("{e:?}")))?;
        me.critic = me
            .critic
            .try_load_record(record("critic.bpk")?)
            .map_err(|e| err(&dir.join("critic.bpk"), format!("{e:?}")))?;
        me.target = me
            .target
            .try_load_record(record("target.bpk")?)
            .map_err(|e| err(&dir.join("target.bpk"), format!("{e:?}")))?;
        me.actor_opt = adam(1e-8, None)
            .from_bytes(Bytes::from_bytes_vec(read("actor_opt.bpk")?))
            .map_err(|e| err(&dir.join("actor_opt.bpk"), format!("{e:?}")))?;
        me.critic_opt = adam(1e-8, None)
            .from_bytes(Bytes::from_bytes_vec(read("critic_opt.bpk")?))
            .map_err(|e| err(&dir.join("critic_opt.bpk"), format!("{e:?}")))?;
        me.actor_eval = None;
        me.critic_eval = None;
        Ok(me)
    }
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().unwrap_or_default().first().copied().unwrap_or(f32::NAN)
}

/// The actor loss of paper eq. 2 on a batch, with the unweighted terms recorded in `stats`:
/// `−λ_Q·Q_1(s, â)/q_scale + λ_ref/(C·d_a)·‖â − ã‖² + λ_Δ·L_Δ(â)`, where ã is the *true* reference (whatever the
/// actor's input saw), L_Δ runs over `cfg.lambda_delta_dims` (all components when unset), and `q_scale` is the
/// batch's mean |Q_1| without gradient under `cfg.q_normalize` (TD3+BC), else 1.
#[allow(clippy::too_many_arguments)]
pub(crate) fn actor_loss(
    cfg: &SpecialistConfig,
    critic: &TwinCritic,
    s: Tensor<2>,
    a_hat: Tensor<2>,
    ref_true: Tensor<2>,
    lambda_q: f32,
    lambda_ref: f32,
    stats: &mut UpdateStats,
) -> Tensor<1> {
    let (c, da) = (cfg.chunk_len, cfg.action_dim);
    let b = a_hat.dims()[0];
    let q_all = critic.q1(s, a_hat.clone());
    let q1 = q_all.clone().mean();
    stats.actor_q = Some(scalar(q1.clone().detach()));
    let q_scale = if cfg.q_normalize { scalar(q_all.detach().abs().mean()).max(1e-6) } else { 1.0 };
    let mut loss = q1.mul_scalar(-lambda_q / q_scale);
    // ‖â − ã‖² / (C·d_a), averaged over the batch = the element mean.
    let sq = a_hat.clone().sub(ref_true).square();
    let deviation = sq.clone().mean();
    stats.actor_deviation = Some(scalar(deviation.clone().detach()));
    // Under per-component weights the penalty is the weighted element mean; the logged deviation is not.
    let penalty = match &cfg.lambda_ref_weights {
        None => deviation,
        Some(w) => {
            let row: Vec<f32> = (0..c * da).map(|i| w[i % da]).collect();
            let w = Tensor::<2>::from_data(TensorData::new(row, [1, c * da]), &sq.device());
            sq.mul(w).mean()
        }
    };
    if lambda_ref != 0.0 {
        loss = loss.add(penalty.mul_scalar(lambda_ref));
    }
    if c > 1 {
        let rows = a_hat.reshape([b, c, da]);
        let diff = rows.clone().narrow(1, 1, c - 1).sub(rows.narrow(1, 0, c - 1));
        let diff = match &cfg.lambda_delta_dims {
            None => diff,
            Some(dims) => {
                let idx: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
                let n = idx.len();
                let idx = Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(idx, [n]), &diff.device());
                diff.select(2, idx)
            }
        };
        // [(C−1)·|dims|]⁻¹ Σ_j ‖â_{j+1} − â_j‖², averaged over the batch = the element mean.
        let smooth = diff.square().mean();
        stats.actor_smoothness = Some(scalar(smooth.clone().detach()));
        if cfg.lambda_delta != 0.0 {
            loss = loss.add(smooth.mul_scalar(cfg.lambda_delta));
        }
    }
    loss
}

/// A ChaCha8 stream position, so a resumed run draws the same numbers it would have drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The 32-byte seed.
    pub seed: [u8; 32],
    /// The stream id.
    pub stream: u64,
    /// The word position within the stream.
    pub word_pos: u128,
}

impl RngState {
    /// Capture `rng`'s position.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self { seed: rng.get_seed(), stream: rng.get_stream(), word_pos: rng.get_word_pos() }
    }

    /// An RNG at this position.
    pub fn restore(&self) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }
}

/// Map env-unit values of a C·d_a chunk to [−1, 1].
pub fn normalise_chunk(x: &[f32], cfg: &SpecialistConfig) -> Vec<f32> {
    let d = cfg.action_dim;
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let (lo, hi) = (cfg.action_low[i % d], cfg.action_high[i % d]);
            (2.0 * (v - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0)
        })
        .collect()
}

/// Map [−1, 1] values of a C·d_a chunk back to env units.
pub fn denormalise_chunk(x: &[f32], cfg: &SpecialistConfig) -> Vec<f32> {
    let d = cfg.action_dim;
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let (lo, hi) = (cfg.action_low[i % d], cfg.action_high[i % d]);
            lo + (v + 1.0) * 0.5 * (hi - lo)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::default_device;
    use crate::replay::{ReplayBuffer, Source, Transition};
    use routerlt_core::ControllerId;

    fn tiny() -> SpecialistConfig {
        let mut cfg = SpecialistConfig::new(2, 1, 2, vec![-1.0], vec![1.0]);
        cfg.actor_hidden = vec![16];
        cfg.critic_hidden = vec![16];
        cfg.batch_size = 8;
        cfg.lambda_delta = 0.1;
        cfg
    }

    fn buffer(cfg: &SpecialistConfig, reward: f32, done: bool) -> ReplayBuffer {
        let mut b = ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, 64);
        for i in 0..16 {
            let x = i as f32 / 16.0;
            b.push(Transition {
                t: i,
                state: vec![x, -x, 0.5],
                reference: vec![0.2, -0.2],
                actions: vec![x - 0.5, 0.5 - x],
                controllers: vec![ControllerId(1); 2],
                rewards: vec![reward, 0.0],
                done,
                next_state: vec![x, x, 0.0],
                next_reference: vec![0.0, 0.0],
                source: Source::Online,
            })
            .unwrap();
        }
        b
    }

    #[test]
    fn terminal_critic_regresses_to_the_realised_return() {
        // done windows: y = r_0 + γ·0 exactly, so Q_1 must approach 1 whatever the bootstrap does.
        let mut cfg = tiny();
        cfg.critic_lr = 3e-3;
        let buf = buffer(&cfg, 1.0, true);
        let mut l = Learner::new(cfg.clone(), &default_device()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut last = UpdateStats::default();
        for _ in 0..300 {
            let batch = buf.sample(8, &mut rng, cfg.gamma, &cfg.action_low, &cfg.action_high);
            last = l.update(&batch);
        }
        assert!((last.q_mean - 1.0).abs() < 0.1, "Q_1 = {}", last.q_mean);
        assert!(last.critic_loss < 0.02, "loss {}", last.critic_loss);
        assert_eq!(l.counters(), LearnerCounters { critic_updates: 300, actor_updates: 150 });
    }

    #[test]
    fn same_seed_is_bitwise_deterministic_and_resume_continues_exactly() {
        let cfg = tiny();
        let buf = buffer(&cfg, 0.5, false);
        let run = |l: &mut Learner, rng: &mut ChaCha8Rng, n: usize| {
            (0..n)
                .map(|_| l.update(&buf.sample(8, rng, cfg.gamma, &cfg.action_low, &cfg.action_high)))
                .collect::<Vec<_>>()
        };
        let mut a = Learner::new(cfg.clone(), &default_device()).unwrap();
        let mut ra = ChaCha8Rng::seed_from_u64(9);
        let first = run(&mut a, &mut ra, 6);
        let dir = tempfile::tempdir().unwrap();
        a.save_state(dir.path()).unwrap();
        let cont_a = run(&mut a, &mut ra.clone(), 6);

        let mut b = Learner::new(cfg.clone(), &default_device()).unwrap();
        let mut rb = ChaCha8Rng::seed_from_u64(9);
        assert_eq!(run(&mut b, &mut rb, 6), first);

        let mut resumed = Learner::load_state(cfg.clone(), dir.path(), &default_device()).unwrap();
        assert_eq!(resumed.counters(), LearnerCounters { critic_updates: 6, actor_updates: 3 });
        let cont_r = run(&mut resumed, &mut rb, 6);
        assert_eq!(cont_r, cont_a, "a resumed learner must continue bit for bit");
        let s = [0.1, 0.2, 0.3];
        assert_eq!(resumed.act_mean(&s, &[0.0, 0.0]), a.act_mean(&s, &[0.0, 0.0]));

        let mut other = cfg;
        other.gamma = 0.5;
        let e = Learner::load_state(other, dir.path(), &default_device()).err().unwrap().to_string();
        assert!(e.contains("learner.json"), "{e}");
    }

    fn t2(v: &[f32], cols: usize) -> Tensor<2> {
        tensor2(v, v.len() / cols, cols, &default_device())
    }

    #[test]
    fn actor_loss_composes_its_terms_as_hand_computed() {
        // C = 2, d_a = 2: â rows (0.5, 0.1), (0.3, 0.4); ã rows (0, 0), (0.1, 0.4).
        let mut cfg = SpecialistConfig::new(2, 1, 2, vec![-1.0; 2], vec![1.0; 2]);
        cfg.actor_hidden = vec![8];
        cfg.critic_hidden = vec![8];
        cfg.lambda_delta = 2.0;
        let critic = TwinCritic::new(&cfg, &mut ChaCha8Rng::seed_from_u64(1), &default_device());
        let (s, a_hat, a_ref) =
            (t2(&[0.3, -0.2, 0.7], 3), t2(&[0.5, 0.1, 0.3, 0.4], 4), t2(&[0.0, 0.0, 0.1, 0.4], 4));
        let run = |cfg: &SpecialistConfig, lq: f32, lr: f32| {
            let mut st = UpdateStats::default();
            let l = scalar(actor_loss(cfg, &critic, s.clone(), a_hat.clone(), a_ref.clone(), lq, lr, &mut st));
            (l, st)
        };
        // deviation = (0.25 + 0.01 + 0.04 + 0) / 4 = 0.075; L_Δ over both components = (0.04 + 0.09) / 2.
        let (l, st) = run(&cfg, 0.0, 4.0);
        assert!((st.actor_deviation.unwrap() - 0.075).abs() < 1e-6);
        assert!((st.actor_smoothness.unwrap() - 0.065).abs() < 1e-6);
        assert!((l - (4.0 * 0.075 + 2.0 * 0.065)).abs() < 1e-6, "{l}");
        // L_Δ over component 0 only (the arm, not the gripper): 0.2² = 0.04.
        let mut arm = cfg.clone();
        arm.lambda_delta_dims = Some(vec![0]);
        let (l, st) = run(&arm, 0.0, 4.0);
        assert!((st.actor_smoothness.unwrap() - 0.04).abs() < 1e-6);
        assert!((l - (0.3 + 0.08)).abs() < 1e-6, "{l}");
        // The Q term: −λ_Q·Q_1(s, â), and with Q-scale normalization −λ_Q·Q_1/|Q_1| (batch of one: −λ_Q·sign).
        let (l, st) = run(&arm, 0.5, 4.0);
        let q = st.actor_q.unwrap();
        assert!((l - (0.38 - 0.5 * q)).abs() < 1e-5, "{l} vs q {q}");
        arm.q_normalize = true;
        let (l, _) = run(&arm, 0.5, 4.0);
        assert!((l - (0.38 - 0.5 * q.signum())).abs() < 1e-5, "{l}");
        // Per-component deviation weights (1, 0.1): (0.25 + 0.1·0.01 + 0.04 + 0.1·0) / 4 = 0.07275 in the loss; the
        // logged deviation stays the unweighted 0.075.
        let mut w = cfg.clone();
        w.lambda_delta = 0.0;
        w.lambda_ref_weights = Some(vec![1.0, 0.1]);
        let (l, st) = run(&w, 0.0, 4.0);
        assert!((st.actor_deviation.unwrap() - 0.075).abs() < 1e-6);
        assert!((l - 4.0 * 0.07275).abs() < 1e-6, "{l}");
    }

    #[test]
    fn the_deviation_is_measured_against_the_true_reference_when_the_input_is_dropped() {
        let mut cfg = tiny();
        cfg.ref_dropout = 1.0;
        cfg.critic_updates_per_actor = 1;
        let buf = buffer(&cfg, 0.0, false);
        let tr = &buf.items()[3];
        let batch = buf.batch_of(&[tr], cfg.gamma, &cfg.action_low, &cfg.action_high);
        let mut l = Learner::new(cfg.clone(), &default_device()).unwrap();
        // The actor's input is always zeroed: â = μ(s, 0); the penalty compares it with ã = (0.2, −0.2).
        let mu = l.act_mean(&tr.state, &[0.0, 0.0]);
        let want = ((mu[0] - 0.2).powi(2) + (mu[1] + 0.2).powi(2)) / 2.0;
        let st = l.update(&batch);
        assert!((st.actor_deviation.unwrap() - want).abs() < 1e-6, "{st:?} vs {want}");
        let zero_ref = (mu[0].powi(2) + mu[1].powi(2)) / 2.0;
        assert!((want - zero_ref).abs() > 1e-3, "the test must tell the two references apart");
    }

    #[test]
    fn a_target_clip_bounds_the_td_target_and_changes_nothing_inside_its_bounds() {
        // A terminal transition with reward 3: y = 3 unclipped, 1 under [0, 1]. The critic's regression target is
        // all the first update's critic loss depends on (same seed, same networks).
        let cfg = tiny();
        let buf = buffer(&cfg, 3.0, true);
        let batch = buf.batch_of(&[&buf.items()[5]], cfg.gamma, &cfg.action_low, &cfg.action_high);
        let loss = |clip: Option<[f32; 2]>| {
            let mut c = cfg.clone();
            c.target_clip = clip;
            let mut l = Learner::new(c, &default_device()).unwrap();
            l.update(&batch)
        };
        let (plain, wide, unit) = (loss(None), loss(Some([0.0, 10.0])), loss(Some([0.0, 1.0])));
        assert_eq!(plain.critic_loss.to_bits(), wide.critic_loss.to_bits(), "a bound the target never reaches");
        assert_eq!(plain.q_mean.to_bits(), unit.q_mean.to_bits(), "the same critic before the step");
        // (q₁ − y)² + (q₂ − y)² with both q near 0: ≈ 2·9 unclipped, ≈ 2·1 clipped.
        assert!(plain.critic_loss > 4.0 * unit.critic_loss, "{} vs {}", plain.critic_loss, unit.critic_loss);
        assert!((unit.critic_loss - 2.0).abs() < 1.0, "{}", unit.critic_loss);
    }

    #[test]
    fn an_offline_only_actor_ignores_the_online_rows_and_the_critics_do_not() {
        // Half the rows offline, half online; the second batch changes only the online rows' references, which
        // the critics never read (they see s, a, r, s', ã'), so only an actor that reads those rows can differ.
        let mut cfg = tiny();
        cfg.critic_updates_per_actor = 1;
        let mut off = buffer(&cfg, 1.0, true);
        let items: Vec<Transition> =
            off.items().iter().map(|t| Transition { source: Source::Offline, ..t.clone() }).collect();
        off = ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, 64);
        for t in items {
            off.push(t).unwrap();
        }
        let on = buffer(&cfg, 0.0, true);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let a =
            crate::replay::sample_mixed(&off, &on, 0.5, 8, &mut rng, cfg.gamma, &cfg.action_low, &cfg.action_high);
        assert_eq!(a.offline, [vec![true; 4], vec![false; 4]].concat());
        let mut b = a.clone();
        for (i, row) in b.reference.chunks_mut(cfg.chunk_dim()).enumerate() {
            if !b.offline[i] {
                row.fill(-0.9);
            }
        }
        let after = |cfg: &SpecialistConfig, batch: &Batch| {
            let mut l = Learner::new(cfg.clone(), &default_device()).unwrap();
            l.update(batch);
            l.act_mean(&[0.3, -0.3, 0.5], &[0.2, -0.2])
        };
        assert_ne!(after(&cfg, &a), after(&cfg, &b), "the default actor learns from every row");
        cfg.actor_offline_only = true;
        assert_eq!(after(&cfg, &a), after(&cfg, &b));
    }

    #[test]
    fn a_residual_actor_starts_within_its_bound_of_the_reference() {
        let mut cfg = tiny();
        cfg.residual_bound = Some(0.05);
        let mut l = Learner::new(cfg, &default_device()).unwrap();
        let a = l.act_mean(&[0.1, 0.2, 0.3], &[0.4, -0.6]);
        assert!((a[0] - 0.4).abs() <= 0.05 + 1e-6 && (a[1] + 0.6).abs() <= 0.05 + 1e-6, "{a:?}");
    }
}
