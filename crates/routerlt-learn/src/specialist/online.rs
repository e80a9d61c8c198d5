//! One episode of phase-local training (or validation) of a specialist through core's [`Runtime`]; the
//! offline → online loop around it is [`super::training`].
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

use super::learner::{Learner, UpdateStats};
use crate::Error;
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
    /// T_own: the episode is truncated (not done: its last window bootstraps) once π_k has owned this many
    /// steps; `None` runs to phase exit or the env's end. A phase episode that has not exited after several times
    /// its usual duration has lost its object (a cable pickup whose grasp failed presses the arm into the table
    /// away from the connector until the time limit): its tail costs UTD × its transitions in updates and fills the
    /// buffer with states the phase does not come back from. Training episodes only; validation runs to the end,
    /// as deployment does.
    pub owned_step_limit: Option<u64>,
    /// A privileged condition on the phase-exit reward (beyond the paper; `None`: every exit pays). An exit that
    /// fails it still ends the episode, unpaid — validation counts it as a failure too.
    pub exit_gate: Option<ExitGate>,
    /// The exit pays only once the generalist has carried the item through the *next* phase (beyond the paper;
    /// `false`: every exit pays). After a paid exit the episode goes on under the generalist until that phase
    /// ends — the privileged phase passes `phase + 1` or the task succeeds: paid — or falls back to `phase` or
    /// below, or the episode ends: unpaid; π_k's last window is then terminal with that outcome as its reward.
    /// Cable's π₁ picks more than the generalist but reaches the fixture less (BENCHMARKS §4): a grasp that
    /// satisfies the pickup exit and then slips in transport earns the same reward as one that holds, and only
    /// the carry's outcome tells them apart. Validation scores the same outcome, so checkpoint choice does too.
    pub carry: bool,
}

/// Pays a phase exit only when the gripper holds the item near its centre: |y| ≤ `tolerance` (m), y being the
/// TCP's offset from the item along the item's own y axis at the exit, from the env's privileged `info.state`
/// through `offset` (the caller's reader of its layout). Cable's pickup: a connector lifted by the far end of its
/// housing counts as picked, then slips or cannot be inserted, and the phase reward alone cannot tell the two apart.
#[derive(Clone, Copy, Debug)]
pub struct ExitGate {
    /// The largest |y| that pays (m).
    pub tolerance: f32,
    /// TCP − item in the item's frame (x, y, z, yaw) from `info.state`; `None`: the state cannot say.
    pub offset: fn(&[f64]) -> Option<[f32; 4]>,
}

impl PartialEq for ExitGate {
    fn eq(&self, other: &Self) -> bool {
        self.tolerance == other.tolerance && std::ptr::fn_addr_eq(self.offset, other.offset)
    }
}

impl ExitGate {
    /// Whether an exit with privileged state `state` pays (a missing or unreadable state never does).
    pub fn holds(&self, state: Option<&[f64]>) -> bool {
        state.and_then(self.offset).is_some_and(|o| o[1].abs() <= self.tolerance)
    }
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
    /// Sums of the updates' diagnostics.
    pub stats: StatsSum,
}

/// Sums of [`UpdateStats`] over a window of updates (the learning curve reports their means).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StatsSum {
    /// Critic updates summed.
    pub updates: u64,
    /// Σ critic loss.
    pub critic_loss: f64,
    /// Σ mean Q_1(s, a) of the batch.
    pub q_mean: f64,
    /// Actor updates summed.
    pub actor_updates: u64,
    /// Σ actor loss.
    pub actor_loss: f64,
    /// Σ mean Q_1(s, â).
    pub actor_q: f64,
    /// Σ ‖â − ã‖² / (C·d_a).
    pub actor_deviation: f64,
    /// Σ L_Δ(â).
    pub actor_smoothness: f64,
    /// λ_Q of the last actor update.
    pub lambda_q: f32,
    /// λ_ref of the last actor update.
    pub lambda_ref: f32,
}

impl StatsSum {
    /// Add one update's statistics.
    pub fn add(&mut self, s: &UpdateStats) {
        self.updates += 1;
        self.critic_loss += f64::from(s.critic_loss);
        self.q_mean += f64::from(s.q_mean);
        if let Some(l) = s.actor_loss {
            self.actor_updates += 1;
            self.actor_loss += f64::from(l);
            self.actor_q += f64::from(s.actor_q.unwrap_or(0.0));
            self.actor_deviation += f64::from(s.actor_deviation.unwrap_or(0.0));
            self.actor_smoothness += f64::from(s.actor_smoothness.unwrap_or(0.0));
            self.lambda_q = s.lambda_q;
            self.lambda_ref = s.lambda_ref;
        }
    }

    /// Mean of a critic-side sum (NaN without updates).
    pub fn per_update(&self, sum: f64) -> f64 {
        if self.updates == 0 { f64::NAN } else { sum / self.updates as f64 }
    }

    /// Mean of an actor-side sum (NaN without actor updates).
    pub fn per_actor_update(&self, sum: f64) -> f64 {
        if self.actor_updates == 0 { f64::NAN } else { sum / self.actor_updates as f64 }
    }
}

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
            return Err(ControllerError::Shape {
                what: "specialist reference",
                expected: format!("{c} rows × {d_a}"),
                got: format!("{} × {}", reference.len(), reference.action_dim()),
            });
        }
        if z.len() != cfg.latent_dim || q.len() != cfg.proprio_dim {
            return Err(ControllerError::Shape {
                what: "specialist z / q",
                expected: format!("{} / {} values", cfg.latent_dim, cfg.proprio_dim),
                got: format!("{} / {}", z.len(), q.len()),
            });
        }
        let r = &reference.as_slice()[..c * d_a];
        self.state.clear();
        self.state.extend_from_slice(z);
        self.state.extend_from_slice(q);
        let chunk = match self.mode {
            Mode::Reference => r.to_vec(),
            Mode::Explore => self.learner.act_sample(&self.state, r, self.rng),
            Mode::Eval => self.learner.act_deployed(&self.state, r),
        };
        *out = ActionChunk::new(d_a, chunk).ok_or_else(|| ControllerError::Shape {
            what: "specialist chunk",
            expected: format!("a multiple of {d_a} values"),
            got: "another length".into(),
        })?;
        Ok(())
    }
}

/// s = (z, q) and ã = ã^VLA_{1:C} of `obs` from one prefix pass of the generalist.
pub(super) fn features(
    generalist: &mut dyn Generalist,
    obs: &Observation,
    c: usize,
) -> Result<(Vec<f32>, Vec<f32>), Error> {
    let mut enc = Encoding::default();
    generalist
        .encode(obs, &mut enc)
        .map_err(|e| Error::Rollout(format!("generalist encode at t={}: {e}", obs.t)))?;
    let mut prop = ActionChunk::empty(generalist.spec().action_dim);
    generalist
        .propose(obs, &enc, &mut prop)
        .map_err(|e| Error::Rollout(format!("generalist propose at t={}: {e}", obs.t)))?;
    if prop.len() < c {
        return Err(Error::Rollout(format!(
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
    /// UTD: critic updates per stored owned transition (0: no learning, e.g. warm-up or evaluation). Fractional
    /// ratios accumulate as credit across transitions and episodes.
    pub utd: f64,
    /// Fraction of each batch drawn from the offline buffer.
    pub offline_fraction: f32,
    /// Updates begin once the offline and online buffers together hold this many transitions; credit earned
    /// before that is dropped, so the realized UTD of the first episodes shows the wait.
    pub min_buffer: usize,
    /// Online transitions before batches take the configured mix; until then they sample both buffers in
    /// proportion to their sizes ([`TrainerConfig::online_mix_min`](super::training::TrainerConfig)).
    pub online_mix_min: usize,
}

impl UpdatePlan {
    /// No learning.
    pub const NONE: Self = Self { utd: 0.0, offline_fraction: 0.0, min_buffer: 1, online_mix_min: 0 };

    /// The offline share of a batch drawn from buffers holding `offline` and `online` transitions.
    pub fn offline_fraction_at(&self, offline: usize, online: usize) -> f32 {
        if online >= self.online_mix_min || offline + online == 0 {
            self.offline_fraction
        } else {
            // Uniform over every stored transition, never below the configured offline share.
            (offline as f32 / (offline + online) as f32).max(self.offline_fraction)
        }
    }
}

/// Where an episode's transitions go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Store {
    /// Into the online buffer, tagged online: online fine-tuning.
    Online,
    /// Only into `sink`, tagged offline: warm-up data for the offline buffer.
    Offline,
    /// Nowhere, and no features are computed: validation episodes.
    Discard,
}

/// Everything one episode borrows.
pub struct EpisodeParts<'a> {
    /// The scene.
    pub env: &'a mut dyn Env,
    /// The runtime (Algorithm 1).
    pub rt: &'a mut Runtime,
    /// The frozen generalist.
    pub generalist: &'a mut dyn Generalist,
    /// Privileged (phase specialist) or constant (full trajectory) selector.
    pub selector: &'a mut dyn PhaseSelector,
    /// The learner whose actor fills π_k's slot.
    pub learner: &'a mut Learner,
    /// The trainer's RNG (exploration noise, batch sampling).
    pub rng: &'a mut ChaCha8Rng,
    /// The offline buffer batches draw from.
    pub offline: &'a ReplayBuffer,
    /// The online buffer.
    pub online: &'a mut ReplayBuffer,
    /// Update credit carried between episodes (fractional UTD).
    pub credit: &'a mut f64,
}

/// Run one episode of π_k's task through the runtime. Transitions go to `sink` (under [`Store::Online`], to the
/// online buffer instead); with `plan.utd > 0` the learner is updated from `offline` + `online` as transitions
/// are stored.
#[allow(clippy::too_many_arguments)]
pub fn run_phase_episode(
    parts: EpisodeParts<'_>,
    task: &PhaseTask,
    mode: Mode,
    anchor_stride: usize,
    seed: u64,
    plan: UpdatePlan,
    store: Store,
    sink: &mut Vec<Transition>,
) -> Result<EpisodeOutcome, Error> {
    let EpisodeParts { env, rt, generalist, selector, learner, rng, offline, online, credit } = parts;
    let cfg = learner.config().clone();
    let c = cfg.chunk_len;
    let k = task
        .controller
        .specialist_index()
        .ok_or_else(|| Error::Rollout("task controller must be a specialist".into()))?;
    let m = rt.config().num_specialists;
    if k >= m {
        return Err(Error::Rollout(format!("specialist π{} is outside a bank of {m}", k + 1)));
    }
    let source = if store == Store::Offline { Source::Offline } else { Source::Online };
    let mut windower = ChunkWindower::new(WindowConfig { chunk_len: c, anchor_stride }, source)?;
    let (mut obs, mut info): (Observation, StepInfo) =
        env.reset(seed, &task.reset).map_err(|e| Error::Rollout(format!("env reset (seed {seed}): {e}")))?;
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
            rt.step(&mut ctl, &obs, Some(&info))
                .map_err(|e| Error::Rollout(format!("runtime at t={}: {e}", obs.t)))?
        };
        let action = rt.action().to_vec();
        let step = env.step(&action).map_err(|e| Error::Rollout(format!("env step at t={}: {e}", obs.t)))?;
        out.steps += 1;
        let owned = step_out.controller == task.controller;
        let was_in_phase = info.privileged_phase == Some(task.phase);
        let (mut reward, phase_done) = if task.full_trajectory {
            (f32::from(u8::from(step.info.stages.success)), false)
        } else {
            let exited = was_in_phase && step.info.privileged_phase.is_some_and(|p| p > task.phase);
            let paid = exited && task.exit_gate.is_none_or(|g| g.holds(step.info.state.as_deref()));
            (f32::from(u8::from(paid)), exited)
        };
        // The step's features come first: the carry below runs the generalist on.
        let record = if store != Store::Discard && (owned || feats.is_some()) {
            let here = match feats.take() {
                Some(f) => f,
                None => features(generalist, &obs, c)?,
            };
            Some((here, features(generalist, &step.observation, c)?))
        } else {
            None
        };
        if task.carry && phase_done && reward > 0.0 {
            let (carried, steps) = carry_through(
                &mut *env,
                &mut *rt,
                &mut *generalist,
                &mut *selector,
                &mut placeholders,
                task.phase,
                step.observation.clone(),
                step.info.clone(),
            )?;
            out.steps += steps;
            reward = f32::from(u8::from(carried));
        }
        if reward > 0.0 {
            out.success = true;
        }
        let terminated = step.terminated || phase_done;
        out.owned_steps += u64::from(owned);
        let limit_hit = !terminated && task.owned_step_limit.is_some_and(|n| out.owned_steps >= n);
        let truncated = step.truncated || limit_hit;
        if let Some((here, next)) = record {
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
                    truncated,
                    next_state: &next.0,
                    next_reference: &next.1,
                },
                &mut produced,
            );
            if owned {
                feats = Some(next);
            }
            out.transitions += produced.len();
            let stored = produced.len();
            for tr in produced.drain(..) {
                // Online transitions go to the buffer only (no copy into `sink`, which nobody reads then).
                if store == Store::Online {
                    online.push(tr).map_err(|e| Error::Rollout(e.to_string()))?;
                } else {
                    sink.push(tr);
                }
            }
            if store == Store::Online && plan.utd > 0.0 && stored > 0 {
                if offline.len() + online.len() < plan.min_buffer.max(1) {
                    *credit = 0.0;
                } else {
                    *credit += plan.utd * stored as f64;
                    while *credit >= 1.0 {
                        let batch = sample_mixed(
                            offline,
                            online,
                            plan.offline_fraction_at(offline.len(), online.len()),
                            cfg.batch_size,
                            rng,
                            cfg.gamma,
                            &cfg.action_low,
                            &cfg.action_high,
                        );
                        let st = learner.update(&batch);
                        out.stats.add(&st);
                        out.updates += 1;
                        *credit -= 1.0;
                    }
                }
            }
        }
        obs = step.observation;
        info = step.info;
        if terminated || truncated {
            break;
        }
    }
    Ok(out)
}

/// After π_k's paid exit from `phase`, run the generalist (every specialist slot a [`ReferenceSpecialist`]
/// placeholder: the privileged selector hands the next phase to the generalist, and the carry stops before π_k
/// could own a step again) until the next phase ends: `true` once the privileged phase passes `phase + 1` or the
/// task succeeds, `false` when it falls back to `phase` or below or the episode ends. Returns the outcome and the
/// env steps it took.
///
/// [`ReferenceSpecialist`]: routerlt_core::ReferenceSpecialist
#[allow(clippy::too_many_arguments)]
fn carry_through(
    env: &mut dyn Env,
    rt: &mut Runtime,
    generalist: &mut dyn Generalist,
    selector: &mut dyn PhaseSelector,
    bank: &mut [Box<dyn Specialist>],
    phase: u32,
    mut obs: Observation,
    mut info: StepInfo,
) -> Result<(bool, u64), Error> {
    let mut steps = 0;
    loop {
        let mut specs: Vec<&mut dyn Specialist> =
            bank.iter_mut().map(|b| b.as_mut() as &mut dyn Specialist).collect();
        let mut ctl =
            Controllers { generalist: &mut *generalist, specialists: &mut specs, selector: &mut *selector };
        rt.step(&mut ctl, &obs, Some(&info))
            .map_err(|e| Error::Rollout(format!("runtime at t={} (carry): {e}", obs.t)))?;
        let action = rt.action().to_vec();
        let st = env.step(&action).map_err(|e| Error::Rollout(format!("env step at t={} (carry): {e}", obs.t)))?;
        steps += 1;
        if st.info.stages.success || st.info.privileged_phase.is_some_and(|p| p > phase + 1) {
            return Ok((true, steps));
        }
        if st.info.privileged_phase.is_some_and(|p| p <= phase) || st.terminated || st.truncated {
            return Ok((false, steps));
        }
        obs = st.observation;
        info = st.info;
    }
}

#[cfg(test)]
mod tests {
    use super::UpdatePlan;

    #[test]
    fn batches_sample_uniformly_until_the_online_buffer_holds_its_minimum() {
        let plan = UpdatePlan { utd: 5.0, offline_fraction: 0.5, min_buffer: 1, online_mix_min: 100 };
        // One online transition beside 299 offline ones: 1/300 of the batch, not half of it.
        assert!((plan.offline_fraction_at(299, 1) - 299.0 / 300.0).abs() < 1e-6);
        assert!((plan.offline_fraction_at(300, 60) - 300.0 / 360.0).abs() < 1e-6);
        // Never below the configured offline share, and the configured share from the minimum on.
        assert_eq!(plan.offline_fraction_at(10, 90), 0.5);
        assert_eq!(plan.offline_fraction_at(3000, 100), 0.5);
        // 0 (the default) keeps the configured share from the first online transition.
        let rlpd = UpdatePlan { online_mix_min: 0, ..plan };
        assert_eq!(rlpd.offline_fraction_at(299, 1), 0.5);
        assert_eq!(plan.offline_fraction_at(0, 0), 0.5);
    }
}
