//! The learner's known-answer check: the same chunked actor–critic on gymnasium Pendulum-v1.
//!
//! There is no VLA there, so the reference is zero, λ_ref = 0 and z is the observation `[cos θ, sin θ, θ̇]`
//! (q is empty). With C = 1 and Δ_b = 1 the learner reduces to TD3 with the twin-min target, whose RL Zoo
//! result at 20k steps is −152 ± 90 (REFERENCES "Known-answer RL check").

use super::config::{Schedule, SpecialistConfig};
use super::learner::Learner;
use crate::replay::{ChunkWindower, ReplayBuffer, Source, StepRecord, WindowConfig};
use burn::tensor::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::{ControllerId, Env, ResetOptions};

/// Options of [`train_pendulum`].
#[derive(Clone, Debug, PartialEq)]
pub struct PendulumOptions {
    /// Env steps of training.
    pub steps: u64,
    /// Seed of the networks, the exploration and the episode initial states.
    pub seed: u64,
    /// C.
    pub chunk_len: usize,
    /// Δ_b (anchor stride).
    pub anchor_stride: usize,
    /// Uniform-random env steps before the actor acts and updates start.
    pub learning_starts: u64,
    /// Critic updates per env step (UTD).
    pub utd: u32,
    /// Evaluation episodes (deterministic mean actions).
    pub eval_episodes: u32,
    /// Hidden widths of actor and critics.
    pub hidden: Vec<usize>,
    /// Mini-batch size.
    pub batch_size: usize,
    /// γ.
    pub gamma: f32,
    /// Adam learning rate of actor and critics.
    pub lr: f64,
    /// Exploration σ in units of the half action range.
    pub action_std: f32,
}

impl Default for PendulumOptions {
    fn default() -> Self {
        // RL Zoo's TD3 Pendulum recipe (γ 0.98, lr 1e-3, noise 0.1 torque-units ≈ 0.05 of the half range);
        // we start learning earlier (1k steps, not 10k) and keep our own 2×256 nets and batch 256.
        Self {
            steps: 20_000,
            seed: 0,
            chunk_len: 1,
            anchor_stride: 1,
            learning_starts: 1_000,
            utd: 1,
            eval_episodes: 10,
            hidden: vec![256, 256],
            batch_size: 256,
            gamma: 0.98,
            lr: 1e-3,
            action_std: 0.1,
        }
    }
}

/// What [`train_pendulum`] measured.
#[derive(Clone, Debug, PartialEq)]
pub struct PendulumReport {
    /// Returns of the evaluation episodes.
    pub eval_returns: Vec<f64>,
    /// Their mean.
    pub mean_return: f64,
    /// Returns of the training episodes, in order.
    pub train_returns: Vec<f64>,
    /// Critic updates done.
    pub updates: u64,
}

/// The pendulum specialist config for these options (`obs_dim` from the env).
pub fn pendulum_config(opts: &PendulumOptions, obs_dim: usize, low: Vec<f32>, high: Vec<f32>) -> SpecialistConfig {
    let mut cfg = SpecialistConfig::new(obs_dim, 0, opts.chunk_len, low, high);
    cfg.actor_hidden = opts.hidden.clone();
    cfg.critic_hidden = opts.hidden.clone();
    cfg.batch_size = opts.batch_size;
    cfg.gamma = opts.gamma;
    cfg.actor_lr = opts.lr;
    cfg.critic_lr = opts.lr;
    cfg.action_std = opts.action_std;
    cfg.target_noise_clip = 2.5 * opts.action_std;
    cfg.lambda_q = Schedule::Constant { value: 1.0 };
    cfg.lambda_ref = Schedule::Constant { value: 0.0 };
    cfg.ref_dropout = 0.0;
    cfg.seed = opts.seed;
    cfg
}

/// Train on `env` (Pendulum-v1) on `device` and evaluate; `progress` is called after every episode with (env
/// steps done, last training return).
pub fn train_pendulum(
    env: &mut dyn Env,
    opts: &PendulumOptions,
    device: &Device,
    progress: &mut dyn FnMut(u64, f64),
) -> Result<PendulumReport, crate::Error> {
    let spec = env.spec().clone();
    let cfg = pendulum_config(opts, spec.proprio_dim, spec.action_low.clone(), spec.action_high.clone());
    let mut learner = Learner::new(cfg.clone(), device)?;
    let wcfg = WindowConfig { chunk_len: opts.chunk_len, anchor_stride: opts.anchor_stride };
    let mut windower = ChunkWindower::new(wcfg, Source::Online)?;
    let mut replay = ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, opts.steps as usize + 1);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xA5A5);
    let zero_ref = vec![0.0f32; cfg.chunk_dim()];
    let (d_a, c) = (cfg.action_dim, cfg.chunk_len);
    let mut report = PendulumReport { eval_returns: vec![], mean_return: 0.0, train_returns: vec![], updates: 0 };
    let mut done_steps = 0u64;
    let mut episode = 0u64;
    let mut out = Vec::new();
    while done_steps < opts.steps {
        let (mut obs, _) = env
            .reset(opts.seed * 1_000_003 + episode, &ResetOptions::default())
            .map_err(|e| crate::Error::Rollout(e.to_string()))?;
        episode += 1;
        windower.reset();
        let mut ret = 0.0f64;
        let mut plan: Vec<f32> = Vec::new();
        let mut k = c;
        loop {
            if k == c {
                plan = if done_steps < opts.learning_starts {
                    (0..c * d_a)
                        .map(|i| rng.random_range(spec.action_low[i % d_a]..=spec.action_high[i % d_a]))
                        .collect()
                } else {
                    learner.act_sample(&obs.proprio, &zero_ref, &mut rng)
                };
                k = 0;
            }
            let action = plan[k * d_a..(k + 1) * d_a].to_vec();
            k += 1;
            let step = env.step(&action).map_err(|e| crate::Error::Rollout(e.to_string()))?;
            ret += step.reward as f64;
            done_steps += 1;
            out.clear();
            windower.push(
                &StepRecord {
                    t: obs.t,
                    state: &obs.proprio,
                    reference: &zero_ref,
                    owned: true,
                    action: &action,
                    controller: ControllerId::specialist(0),
                    reward: step.reward,
                    terminated: step.terminated,
                    truncated: step.truncated || done_steps >= opts.steps,
                    next_state: &step.observation.proprio,
                    next_reference: &zero_ref,
                },
                &mut out,
            );
            for tr in out.drain(..) {
                replay.push(tr).map_err(|e| crate::Error::Rollout(e.to_string()))?;
            }
            if done_steps >= opts.learning_starts && !replay.is_empty() {
                for _ in 0..opts.utd {
                    let batch =
                        replay.sample(cfg.batch_size, &mut rng, cfg.gamma, &cfg.action_low, &cfg.action_high);
                    learner.update(&batch);
                    report.updates += 1;
                }
            }
            let end = step.terminated || step.truncated || done_steps >= opts.steps;
            obs = step.observation;
            if end {
                break;
            }
        }
        report.train_returns.push(ret);
        progress(done_steps, ret);
    }
    report.eval_returns = evaluate(env, &mut learner, opts.eval_episodes, &zero_ref)?;
    report.mean_return = report.eval_returns.iter().sum::<f64>() / report.eval_returns.len().max(1) as f64;
    Ok(report)
}

/// Mean-action episodes on fixed evaluation seeds (disjoint from the training seeds).
fn evaluate(
    env: &mut dyn Env,
    learner: &mut Learner,
    episodes: u32,
    zero_ref: &[f32],
) -> Result<Vec<f64>, crate::Error> {
    let (d_a, c) = (learner.config().action_dim, learner.config().chunk_len);
    let mut returns = Vec::new();
    for e in 0..episodes {
        let (mut obs, _) = env
            .reset(u64::MAX - e as u64, &ResetOptions::default())
            .map_err(|e| crate::Error::Rollout(e.to_string()))?;
        let mut ret = 0.0f64;
        let mut plan = Vec::new();
        let mut k = c;
        loop {
            if k == c {
                plan = learner.act_mean(&obs.proprio, zero_ref);
                k = 0;
            }
            let step = env.step(&plan[k * d_a..(k + 1) * d_a]).map_err(|e| crate::Error::Rollout(e.to_string()))?;
            k += 1;
            ret += step.reward as f64;
            obs = step.observation;
            if step.terminated || step.truncated {
                break;
            }
        }
        returns.push(ret);
    }
    Ok(returns)
}
