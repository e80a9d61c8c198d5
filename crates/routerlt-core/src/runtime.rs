//! `Runtime::step`: Algorithm 1's boundary-aware deployment loop, one control step at a time.
//!
//! The runtime owns the state of Algorithm 1 (the stabilizer, the latent window, the action queue, the buffers)
//! but not the controllers: they are lent for each step through [`Controllers`], so a trainer can update an
//! actor between steps and the same code serves evaluation, data collection and online RL.
//!
//! Faults never reach the actuator: a failed or non-finite encoding makes the decision a below-exit decision for
//! every specialist; a failed or non-finite proposal is discarded and the generalist replans once, then a hold
//! action is queued; a failed or non-finite specialist chunk is replaced by the generalist's reference (a fallback
//! plan); every action is clamped to the bounds. Each such event is reported in [`Faults`].

use crate::{
    ActionChunk, ActionQueue, ConfigError, ControllerId, Encoding, Generalist, Observation, Phase, PhaseSelector,
    Provenance, ProvenanceViolation, SelectorInput, Specialist, Stabilizer, StabilizerParams, StepInfo,
    window::LatentWindow,
};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Static configuration of the runtime.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RuntimeConfig {
    /// Δ_r: router query interval in control steps (a decision when `t mod Δ_r == 0`).
    pub delta_r: usize,
    /// C_VLA: actions queued from a generalist proposal.
    pub c_vla: usize,
    /// C: length of the reference ã_t handed to a specialist.
    pub c_spec: usize,
    /// W: latents in the selector window.
    pub window: usize,
    /// Δ: window stride in control steps (a multiple of Δ_r).
    pub stride: usize,
    /// d_z.
    pub latent_dim: usize,
    /// η.
    pub eta: StabilizerParams,
    /// M: number of specialists in the bank.
    pub num_specialists: usize,
    /// Lower action bounds.
    pub action_low: Vec<f32>,
    /// Upper action bounds.
    pub action_high: Vec<f32>,
    /// Action executed when no finite chunk can be had (default: zeros clamped to the bounds).
    pub hold_action: Option<Vec<f32>>,
}

impl RuntimeConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |field: &'static str, message: String| Err(ConfigError::Runtime { field, message });
        if self.c_vla == 0 {
            return err("c_vla", "c_vla must be at least 1".into());
        }
        if self.c_spec == 0 {
            return err("c_spec", "c_spec must be at least 1".into());
        }
        if self.num_specialists == 0 {
            return err("num_specialists", "num_specialists must be at least 1".into());
        }
        crate::window::validate_window(self.window, self.stride, self.delta_r).map_err(ConfigError::in_runtime)?;
        self.eta.validate().map_err(ConfigError::in_runtime)?;
        if self.latent_dim == 0 {
            return err("latent_dim", "latent_dim must be at least 1".into());
        }
        if self.action_low.is_empty() || self.action_low.len() != self.action_high.len() {
            return err(
                "action_low",
                format!(
                    "action_low ({}) and action_high ({}) must be non-empty and of equal length",
                    self.action_low.len(),
                    self.action_high.len()
                ),
            );
        }
        if let Some(i) = (0..self.action_low.len()).find(|&i| {
            !(self.action_low[i].is_finite() && self.action_high[i].is_finite())
                || self.action_low[i] > self.action_high[i]
        }) {
            return err("action_low", format!("action bound {i} is not a finite interval"));
        }
        if let Some(h) = &self.hold_action
            && (h.len() != self.action_low.len() || h.iter().any(|v| !v.is_finite()))
        {
            return err("hold_action", "hold_action must be finite with one value per action dimension".into());
        }
        Ok(())
    }

    /// d_a.
    pub fn action_dim(&self) -> usize {
        self.action_low.len()
    }
}

/// The controllers lent to one [`Runtime::step`].
pub struct Controllers<'a, 'b> {
    /// π_VLA (+ frozen encoder).
    pub generalist: &'a mut dyn Generalist,
    /// π_1 … π_M, in bank order.
    pub specialists: &'a mut [&'b mut dyn Specialist],
    /// f_φ (learned or privileged).
    pub selector: &'a mut dyn PhaseSelector,
}

/// Fault events of one step. None of them lets a stale or non-finite action reach the actuator.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Faults {
    /// The generalist's encode call failed or returned a malformed/non-finite z_t.
    pub encode_failed: bool,
    /// The posterior had non-finite values (counted as below-exit for every specialist).
    pub nonfinite_posterior: bool,
    /// A generalist proposal failed or was non-finite and was discarded.
    pub bad_proposal: bool,
    /// A specialist chunk failed or was non-finite; the generalist reference was queued instead.
    pub bad_specialist_chunk: bool,
    /// No finite chunk could be had; the hold action was queued.
    pub hold: bool,
    /// The action was clamped to the bounds.
    pub clamped: bool,
}

impl Faults {
    /// Whether any fault occurred.
    pub fn any(&self) -> bool {
        self.names().next().is_some()
    }

    /// Names of the faults that occurred (the trace's `faults` field).
    pub fn names(&self) -> impl Iterator<Item = &'static str> {
        [
            (self.encode_failed, "encode_failed"),
            (self.nonfinite_posterior, "nonfinite_posterior"),
            (self.bad_proposal, "bad_proposal"),
            (self.bad_specialist_chunk, "bad_specialist_chunk"),
            (self.hold, "hold"),
            (self.clamped, "clamped"),
        ]
        .into_iter()
        .filter_map(|(on, name)| on.then_some(name))
    }
}

/// What one step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutput {
    /// Control step t.
    pub t: u64,
    /// c_t, the owner of this step's action.
    pub controller: ControllerId,
    /// ψ_t.
    pub phase: Phase,
    /// Whether t was a router decision.
    pub decision: bool,
    /// Whether the queue was (re)filled at this step.
    pub new_plan: bool,
    /// Provenance of the executed action.
    pub provenance: Provenance,
    /// Fault events.
    pub faults: Faults,
    /// Generalist prefix passes ([`Generalist::encode`]) this step: 0 or 1.
    pub generalist_forwards: u32,
    /// Generalist proposals ([`Generalist::propose`]) this step.
    pub generalist_proposals: u32,
}

/// A step that could not be completed.
#[derive(Clone, Debug, PartialEq)]
pub enum RuntimeError {
    /// The controllers lent do not match the configuration.
    Mismatch(String),
    /// The provenance audit fired: an action would have been executed from a superseded plan or an inactive
    /// controller. This is a bug in the runtime, reported loudly rather than executed.
    Provenance(ProvenanceViolation),
}

impl fmt::Display for RuntimeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Mismatch(s) => write!(f, "controllers do not match the runtime config: {s}"),
            Self::Provenance(v) => write!(f, "provenance audit failed: {v}"),
        }
    }
}

impl std::error::Error for RuntimeError {}

/// Algorithm 1's deployment state.
pub struct Runtime {
    cfg: RuntimeConfig,
    stabilizer: Stabilizer,
    window: LatentWindow,
    queue: ActionQueue,
    t: u64,
    c_prev: ControllerId,
    enc: Encoding,
    posterior: Vec<f32>,
    proposal: ActionChunk,
    reference: ActionChunk,
    spec_out: ActionChunk,
    action: Vec<f32>,
    hold: Vec<f32>,
}

impl Runtime {
    /// A runtime at t = 0 with c_{-1} = π_VLA and an empty queue.
    pub fn new(cfg: RuntimeConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let d_a = cfg.action_dim();
        let stabilizer = Stabilizer::new(cfg.eta, cfg.num_specialists).map_err(ConfigError::in_runtime)?;
        let window = LatentWindow::new(cfg.window, cfg.stride, cfg.delta_r, cfg.latent_dim)
            .map_err(ConfigError::in_runtime)?;
        let mut hold = cfg.hold_action.clone().unwrap_or_else(|| vec![0.0; d_a]);
        for ((h, lo), hi) in hold.iter_mut().zip(&cfg.action_low).zip(&cfg.action_high) {
            *h = h.clamp(*lo, *hi);
        }
        let mut posterior = vec![0.0; cfg.num_specialists + 1];
        posterior[0] = 1.0;
        Ok(Self {
            stabilizer,
            window,
            queue: ActionQueue::new(d_a),
            t: 0,
            c_prev: ControllerId::GENERALIST,
            enc: Encoding::default(),
            posterior,
            proposal: ActionChunk::empty(d_a),
            reference: ActionChunk::empty(d_a),
            spec_out: ActionChunk::empty(d_a),
            action: vec![0.0; d_a],
            hold,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RuntimeConfig {
        &self.cfg
    }

    /// Start a new episode: t = 0, c_{-1} = π_VLA, PRE, empty queue and window.
    pub fn reset(&mut self) {
        self.stabilizer.reset();
        self.window.reset();
        self.queue.reset();
        self.t = 0;
        self.c_prev = ControllerId::GENERALIST;
        self.posterior.fill(0.0);
        self.posterior[0] = 1.0;
    }

    /// a_t of the last step (finite, within bounds).
    pub fn action(&self) -> &[f32] {
        &self.action
    }

    /// The most recent encoding (z_t of the last prefix pass).
    pub fn encoding(&self) -> &Encoding {
        &self.enc
    }

    /// The most recent posterior p_t (held between decisions).
    pub fn posterior(&self) -> &[f32] {
        &self.posterior
    }

    /// The stabilizer phase ψ of the last decision.
    pub fn phase(&self) -> Phase {
        self.stabilizer.phase()
    }

    /// Control steps executed this episode.
    pub fn t(&self) -> u64 {
        self.t
    }

    /// Queued, unexecuted actions.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    fn encode(&mut self, ctl: &mut Controllers<'_, '_>, obs: &Observation, faults: &mut Faults) -> bool {
        let ok = ctl.generalist.encode(obs, &mut self.enc).is_ok()
            && self.enc.z.len() == self.cfg.latent_dim
            && self.enc.z.iter().all(|v| v.is_finite());
        self.enc.t = self.t;
        faults.encode_failed |= !ok;
        ok
    }

    fn propose(&mut self, ctl: &mut Controllers<'_, '_>, obs: &Observation, faults: &mut Faults) -> (bool, u32) {
        // A non-finite proposal is discarded and the generalist replans once (a sampling generalist may succeed).
        for attempt in 1..=2 {
            let ok = ctl.generalist.propose(obs, &self.enc, &mut self.proposal).is_ok()
                && !self.proposal.is_empty()
                && self.proposal.action_dim() == self.cfg.action_dim()
                && self.proposal.is_finite();
            if ok {
                return (true, attempt);
            }
            faults.bad_proposal = true;
        }
        (false, 2)
    }

    /// Whether `ctl` fits this runtime: one specialist per configured slot, a selector over the whole bank, and
    /// every specialist emitting chunks of the configured C. A specialist trained with another C would otherwise
    /// run with chunks of its own length, so C (and with it the cadence the paper's protocol fixes) would silently
    /// differ from the config. [`run_episode`](crate::run_episode) checks this before the env is reset, and every
    /// step checks it again (the bank is lent per step).
    pub fn check_controllers(&self, ctl: &Controllers<'_, '_>) -> Result<(), RuntimeError> {
        if ctl.specialists.len() != self.cfg.num_specialists {
            return Err(RuntimeError::Mismatch(format!(
                "{} specialists lent, config has {}",
                ctl.specialists.len(),
                self.cfg.num_specialists
            )));
        }
        if ctl.selector.num_controllers() != self.cfg.num_specialists + 1 {
            return Err(RuntimeError::Mismatch(format!(
                "selector predicts {} controllers, the bank has {}",
                ctl.selector.num_controllers(),
                self.cfg.num_specialists + 1
            )));
        }
        for (k, s) in ctl.specialists.iter().enumerate() {
            if s.chunk_len() != self.cfg.c_spec {
                return Err(RuntimeError::Mismatch(format!(
                    "specialist {} emits chunks of C = {}, the config has C = {}",
                    k + 1,
                    s.chunk_len(),
                    self.cfg.c_spec
                )));
            }
        }
        Ok(())
    }

    /// One control step of Algorithm 1 on observation o_t. `info` is handed to the selector as privileged input
    /// (oracles read it; learned selectors ignore it).
    pub fn step(
        &mut self,
        ctl: &mut Controllers<'_, '_>,
        obs: &Observation,
        info: Option<&StepInfo>,
    ) -> Result<StepOutput, RuntimeError> {
        self.check_controllers(ctl)?;
        let t = self.t;
        let mut faults = Faults::default();
        let mut forwards = 0;
        let mut proposals = 0;
        let mut encoded = false;
        let decision = t.is_multiple_of(self.cfg.delta_r as u64);
        let mut c = self.c_prev;
        if decision {
            encoded = self.encode(ctl, obs, &mut faults);
            forwards += 1;
            if encoded {
                self.window.push(&self.enc.z);
                let input = SelectorInput {
                    window: self.window.as_slice(),
                    w: self.window.w(),
                    d_z: self.window.d_z(),
                    observation: obs,
                    privileged: info,
                };
                ctl.selector.posterior(&input, &mut self.posterior);
            } else {
                self.posterior.fill(f32::NAN);
            }
            faults.nonfinite_posterior = self.posterior.iter().any(|p| !p.is_finite());
            c = self.stabilizer.decide(&self.posterior).controller();
        }
        if c != self.c_prev {
            self.queue.clear();
        }
        let new_plan = self.queue.is_empty();
        if new_plan {
            if !decision {
                encoded = self.encode(ctl, obs, &mut faults);
                forwards += 1;
            }
            let (proposed, n) = if encoded { self.propose(ctl, obs, &mut faults) } else { (false, 0) };
            proposals += n;
            if !proposed {
                faults.hold = true;
                self.queue.push_plan(ControllerId::GENERALIST, t, &self.hold, true);
            } else if let Some(k) = c.specialist_index() {
                self.reference.set_rows(self.proposal.prefix(self.cfg.c_spec).as_slice());
                let spec = &mut ctl.specialists[k];
                let ok = spec.act(&self.enc.z, &obs.proprio, &self.reference, &mut self.spec_out).is_ok()
                    && !self.spec_out.is_empty()
                    && self.spec_out.action_dim() == self.cfg.action_dim()
                    && self.spec_out.is_finite();
                if ok {
                    self.queue.push_plan(c, t, self.spec_out.as_slice(), false);
                } else {
                    faults.bad_specialist_chunk = true;
                    self.queue.push_plan(ControllerId::GENERALIST, t, self.reference.as_slice(), true);
                }
            } else {
                let n = self.cfg.c_vla.min(self.proposal.len());
                self.queue.push_plan(c, t, &self.proposal.as_slice()[..n * self.cfg.action_dim()], false);
            }
        }
        let (prov, a) = self.queue.pop_front().expect("the queue was just refilled");
        self.action.copy_from_slice(a);
        self.queue.audit(&prov, c).map_err(RuntimeError::Provenance)?;
        for ((v, lo), hi) in self.action.iter_mut().zip(&self.cfg.action_low).zip(&self.cfg.action_high) {
            let clamped = v.clamp(*lo, *hi);
            faults.clamped |= clamped != *v;
            *v = clamped;
        }
        self.c_prev = c;
        self.t += 1;
        Ok(StepOutput {
            t,
            controller: c,
            phase: self.stabilizer.phase(),
            decision,
            new_plan,
            provenance: prov,
            faults,
            generalist_forwards: forwards,
            generalist_proposals: proposals,
        })
    }
}
