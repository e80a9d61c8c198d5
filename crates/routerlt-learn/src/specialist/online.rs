//! Phase-local offline → online training of one specialist through core's [`Runtime`].
//!
//! Every episode runs the runtime with the privileged selector, so π_k owns exactly its privileged phase
//! window (the VLA drives before it). The trainer steps the runtime itself rather than calling
//! [`routerlt_core::run_episode`]: the controllers are lent per step, so the learner can be updated between steps
//! (UTD updates per env step while π_k owns control).
//!
//! Rewards (DESIGN §4): a phase specialist gets 1 when its phase-exit condition is met — the privileged phase
//! advances past its phase — and its episode ends there (done); 0 otherwise. The full-trajectory ablation gets
//! the sparse task-success reward over all phases. The RL state at step t is s_t = (z_t, q_t) with z_t and the
//! reference ã_t = ã^VLA_{t,1:C} from a prefix pass of the frozen generalist on o_t (computed by the trainer for
//! every owned step, so windows anchored between replans see their own z_t and ã_t).

use super::learner::Learner;
use crate::replay::{ChunkWindower, ReplayBuffer, Source, StepRecord, Transition, WindowConfig, sample_mixed};
use rand_chacha::ChaCha8Rng;
use routerlt_core::{
    ActionChunk, ControllerError, ControllerId, Controllers, Encoding, Env, Generalist, Observation, PhaseSelector,
    ResetOptions, Runtime, Specialist, StepInfo,
};

/// How the specialist slot acts in an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Execute the VLA reference (warm-up / offline data); transitions are owned by π_VLA.
    Reference,
    /// Sample from π_k(· | s, ã) (online exploration).
    Explore,
    /// The deterministic mean (evaluation).
    Eval,
}

/// What the specialist is trained for.
#[derive(Clone, Debug, PartialEq)]
pub struct PhaseTask {
    /// π_k's id in the bank.
    pub controller: ControllerId,
    /// Index of π_k's privileged phase in `EnvSpec::phase_names`.
    pub phase: u32,
    /// Full-trajectory ablation: task-success reward, the episode runs to the env's end.
    pub full_trajectory: bool,
    /// Reset options of every episode.
    pub reset: ResetOptions,
}

/// Outcome of one training/evaluation episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeOutcome {
    /// Reset seed.
    pub seed: u64,
    /// Executed env steps.
    pub steps: u64,
    /// Steps π_k owned.
    pub owned_steps: u64,
    /// Whether the reward was earned (phase exit, or task success).
    pub success: bool,
    /// Transitions produced.
    pub transitions: usize,
    /// Critic updates done during the episode.
    pub updates: u64,
}

/// An error of the online loop (env, runtime or generalist), as text naming the part that failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OnlineError(pub String);

impl std::fmt::Display for OnlineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for OnlineError {}

/// The specialist slot lent to the runtime for one step.
struct Acting<'a> {
    learner: &'a mut Learner,
    rng: &'a mut ChaCha8Rng,
    mode: Mode,
    state: Vec<f32>,
}

impl Specialist for Acting<'_> {
    fn chunk_len(&self) -> usize {
        self.learner.config().chunk_len
    }

    fn act(
        &mut self,
        z: &[f32],
        q: &[f32],
        reference: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        let cfg = self.learner.config();
        let (c, d_a) = (cfg.chunk_len, cfg.action_dim);
        if reference.len() < c || reference.action_dim() != d_a {
            return Err(ControllerError(format!(
                "reference has {} rows × {}, need {c} × {d_a}",
                reference.len(),
                reference.action_dim()
            )));
        }
        if z.len() != cfg.latent_dim || q.len() != cfg.proprio_dim {
            return Err(ControllerError(format!(
                "specialist expects z {} / q {}, got {} / {}",
                cfg.latent_dim,
                cfg.proprio_dim,
                z.len(),
                q.len()
            )));
        }
        let r = &reference.as_slice()[..c * d_a];
        self.state.clear();
        self.state.extend_from_slice(z);
        self.state.extend_from_slice(q);
        let chunk = match self.mode {
            Mode::Reference => r.to_vec(),
            Mode::Explore => self.learner.act_sample(&self.state, r, self.rng),
            Mode::Eval => self.learner.act_mean(&self.state, r),
        };
        *out = ActionChunk::new(d_a, chunk).ok_or_else(|| ControllerError("bad chunk".into()))?;
        Ok(())
    }
}

/// s = (z, q) and ã = ã^VLA_{1:C} of `obs` from one prefix pass of the generalist.
fn features(
    generalist: &mut dyn Generalist,
    obs: &Observation,
    c: usize,
) -> Result<(Vec<f32>, Vec<f32>), OnlineError> {
    let mut enc = Encoding::default();
    generalist.encode(obs, &mut enc).map_err(|e| OnlineError(format!("generalist encode at t={}: {e}", obs.t)))?;
    let mut prop = ActionChunk::empty(generalist.spec().action_dim);
    generalist
        .propose(obs, &enc, &mut prop)
        .map_err(|e| OnlineError(format!("generalist propose at t={}: {e}", obs.t)))?;
    if prop.len() < c {
        return Err(OnlineError(format!(
            "generalist proposal has {} rows, the specialist needs C = {c}",
            prop.len()
        )));
    }
    let mut s = enc.z;
    s.extend_from_slice(&obs.proprio);
    Ok((s, prop.prefix(c).into_vec()))
}

/// The update schedule while an episode runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdatePlan {
    /// Critic updates per owned env step (0: no learning, e.g. warm-up or evaluation).
    pub utd: u32,
    /// Fraction of each batch drawn from the offline buffer.
    pub offline_fraction: f32,
    /// Do not update before the online buffer holds this many transitions.
    pub min_online: usize,
}

/// Run one episode of π_k's task through the runtime. Transitions go to `sink` (and, with `plan.utd > 0`,
/// the learner is updated from `offline` + `online` between steps).
#[allow(clippy::too_many_arguments)]
pub fn run_phase_episode(
    env: &mut dyn Env,
    rt: &mut Runtime,
    generalist: &mut dyn Generalist,
    selector: &mut dyn PhaseSelector,
    learner: &mut Learner,
    task: &PhaseTask,
    mode: Mode,
    anchor_stride: usize,
    seed: u64,
    rng: &mut ChaCha8Rng,
    offline: &ReplayBuffer,
    online: &mut ReplayBuffer,
    plan: UpdatePlan,
    sink_offline: bool,
    sink: &mut Vec<Transition>,
) -> Result<EpisodeOutcome, OnlineError> {
    let cfg = learner.config().clone();
    let c = cfg.chunk_len;
    let k = task
        .controller
        .specialist_index()
        .ok_or_else(|| OnlineError("task controller must be a specialist".into()))?;
    let m = rt.config().num_specialists;
    if k >= m {
        return Err(OnlineError(format!("specialist π{} is outside a bank of {m}", k + 1)));
    }
    let source = if sink_offline { Source::Offline } else { Source::Online };
    let mut windower =
        ChunkWindower::new(WindowConfig { chunk_len: c, anchor_stride }, source).map_err(OnlineError)?;
    let (mut obs, mut info): (Observation, StepInfo) =
        env.reset(seed, &task.reset).map_err(|e| OnlineError(format!("env reset (seed {seed}): {e}")))?;
    rt.reset();
    generalist.reset(seed);
    selector.reset();
    let mut out = EpisodeOutcome { seed, ..Default::default() };
    let mut feats: Option<(Vec<f32>, Vec<f32>)> = None;
    let mut produced = Vec::new();
    let mut placeholders: Vec<Box<dyn Specialist>> = (0..m)
        .map(|_| Box::new(routerlt_core::ReferenceSpecialist { chunk_len: c }) as Box<dyn Specialist>)
        .collect();
    loop {
        let step_out = {
            let mut acting = Acting { learner, rng, mode, state: Vec::new() };
            let mut slot: Option<&mut dyn Specialist> = Some(&mut acting);
            let mut bank: Vec<&mut dyn Specialist> = Vec::with_capacity(m);
            for (i, p) in placeholders.iter_mut().enumerate() {
                match slot.take() {
                    Some(a) if i == k => bank.push(a),
                    other => {
                        slot = other;
                        bank.push(p.as_mut());
                    }
                }
            }
            let mut ctl = Controllers { generalist, specialists: &mut bank, selector };
            rt.step(&mut ctl, &obs, Some(&info)).map_err(|e| OnlineError(format!("runtime at t={}: {e}", obs.t)))?
        };
        let action = rt.action().to_vec();
        let step = env.step(&action).map_err(|e| OnlineError(format!("env step at t={}: {e}", obs.t)))?;
        out.steps += 1;
        let owned = step_out.controller == task.controller;
        let was_in_phase = info.privileged_phase == Some(task.phase);
        let (reward, phase_done) = if task.full_trajectory {
            (f32::from(u8::from(step.info.stages.success)), false)
        } else {
            let exited = was_in_phase && step.info.privileged_phase.is_some_and(|p| p > task.phase);
            (f32::from(u8::from(exited)), exited)
        };
        if reward > 0.0 {
            out.success = true;
        }
        let terminated = step.terminated || phase_done;
        if owned || feats.is_some() {
            out.owned_steps += u64::from(owned);
            let here = match feats.take() {
                Some(f) => f,
                None => features(generalist, &obs, c)?,
            };
            let next = features(generalist, &step.observation, c)?;
            let controller = if mode == Mode::Reference { ControllerId::GENERALIST } else { task.controller };
            windower.push(
                &StepRecord {
                    t: obs.t,
                    state: &here.0,
                    reference: &here.1,
                    owned,
                    action: &action,
                    controller,
                    reward,
                    terminated,
                    truncated: step.truncated,
                    next_state: &next.0,
                    next_reference: &next.1,
                },
                &mut produced,
            );
            if owned {
                feats = Some(next);
            }
            out.transitions += produced.len();
            for tr in produced.drain(..) {
                if !sink_offline {
                    online.push(tr.clone()).map_err(|e| OnlineError(e.to_string()))?;
                }
                sink.push(tr);
            }
            if owned && plan.utd > 0 && online.len() >= plan.min_online.max(1) {
                for _ in 0..plan.utd {
                    let batch = sample_mixed(
                        offline,
                        online,
                        plan.offline_fraction,
                        cfg.batch_size,
                        rng,
                        cfg.gamma,
                        &cfg.action_low,
                        &cfg.action_high,
                    );
                    learner.update(&batch);
                    out.updates += 1;
                }
            }
        }
        obs = step.observation;
        info = step.info;
        if terminated || step.truncated {
            break;
        }
    }
    Ok(out)
}
