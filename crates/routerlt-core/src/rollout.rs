//! One episode through the runtime: the loop every evaluation, data collection and online-RL rollout shares.

use crate::{
    ControllerId, Controllers, Encoding, Env, EnvError, Observation, ResetOptions, Runtime, RuntimeError,
    StageFlags, Step, StepInfo, StepOutput,
};
use std::fmt;

/// Everything about one executed step, handed to the per-step callback.
pub struct StepContext<'a> {
    /// o_t, the observation the action was chosen on.
    pub observation: &'a Observation,
    /// Privileged info of o_t.
    pub info: &'a StepInfo,
    /// What the runtime did.
    pub output: &'a StepOutput,
    /// a_t as executed.
    pub action: &'a [f32],
    /// p_t (held between decisions).
    pub posterior: &'a [f32],
    /// The latest encoding (z_t at decisions and refills).
    pub encoding: &'a Encoding,
    /// The env's response (o_{t+1}, r_t, termination, info of o_{t+1}).
    pub step: &'a Step,
}

/// Episode-level outcome.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeSummary {
    /// Reset seed.
    pub seed: u64,
    /// Executed steps.
    pub steps: u64,
    /// Σ r_t.
    pub total_reward: f64,
    /// Ended in a terminal state.
    pub terminated: bool,
    /// Ended by the time limit.
    pub truncated: bool,
    /// Stages reached at any step.
    pub stages: StageFlags,
    /// Controller changes (c_t ≠ c_{t−1}, with c_{−1} = π_VLA).
    pub switches: u32,
    /// Steps at which any fault occurred.
    pub fault_steps: u32,
}

/// A rollout that could not be completed.
#[derive(Clone, Debug, PartialEq)]
pub enum RolloutError {
    /// The env failed.
    Env(EnvError),
    /// The runtime failed.
    Runtime(RuntimeError),
}

impl fmt::Display for RolloutError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Env(e) => write!(f, "env: {e}"),
            Self::Runtime(e) => write!(f, "runtime: {e}"),
        }
    }
}

impl std::error::Error for RolloutError {}

/// Reset `env` with `seed`, reset the runtime, and step until termination or truncation. `on_step` sees every
/// executed step; returning `false` from it stops the episode early (e.g. a phase-local RL episode ending at its
/// phase exit) — the summary then reports neither terminated nor truncated unless the env said so.
pub fn run_episode(
    env: &mut dyn Env,
    rt: &mut Runtime,
    ctl: &mut Controllers<'_, '_>,
    seed: u64,
    opts: &ResetOptions,
    on_step: &mut dyn FnMut(&StepContext<'_>) -> bool,
) -> Result<EpisodeSummary, RolloutError> {
    rt.check_controllers(ctl).map_err(RolloutError::Runtime)?;
    let (mut obs, mut info) = env.reset(seed, opts).map_err(RolloutError::Env)?;
    rt.reset();
    // Controllers reseed from the episode seed so an episode replays bitwise whatever ran before it.
    ctl.generalist.reset(seed);
    for (k, s) in ctl.specialists.iter_mut().enumerate() {
        s.reset(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(k as u64 + 1));
    }
    ctl.selector.reset();
    let mut sum = EpisodeSummary { seed, stages: info.stages, ..Default::default() };
    let mut prev = ControllerId::GENERALIST;
    loop {
        let out = rt.step(ctl, &obs, Some(&info)).map_err(RolloutError::Runtime)?;
        let step = env.step(rt.action()).map_err(RolloutError::Env)?;
        sum.steps += 1;
        sum.total_reward += f64::from(step.reward);
        sum.stages = sum.stages.union(step.info.stages);
        sum.switches += u32::from(out.controller != prev);
        sum.fault_steps += u32::from(out.faults.any());
        prev = out.controller;
        let ctx = StepContext {
            observation: &obs,
            info: &info,
            output: &out,
            action: rt.action(),
            posterior: rt.posterior(),
            encoding: rt.encoding(),
            step: &step,
        };
        let keep_going = on_step(&ctx);
        sum.terminated = step.terminated;
        sum.truncated = step.truncated;
        if step.terminated || step.truncated || !keep_going {
            return Ok(sum);
        }
        obs = step.observation;
        info = step.info;
    }
}
