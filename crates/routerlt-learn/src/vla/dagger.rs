//! DAgger rollouts (Ross et al., 2011): the generalist drives, an expert labels every state it visits.
//!
//! Behaviour cloning only sees states near the demonstrator's paths; a chunked policy that executes C_VLA actions
//! open loop drifts off them. Labelling the generalist's own rollouts with the expert gives the corrections for
//! exactly those states. The expert is a closure so this crate stays free of any simulator.

use super::{DemoEpisode, DemoFrame, Vla, frames_of};
use routerlt_core::{Env, ResetOptions};

/// One labelled rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct DaggerRollout {
    /// The visited states with the expert's labels (the generalist's actions were executed).
    pub episode: DemoEpisode,
    /// Whether the generalist completed the task.
    pub success: bool,
}

/// Roll `vla` out on `env` from `seed` for at most `max_steps`, executing `c_vla` actions of each proposal, and
/// label every visited state with `expert(env)` — called once per step, before the step, so a stateful expert
/// follows the states the generalist leads it to.
pub fn dagger_rollout<E: Env + ?Sized>(
    vla: &Vla,
    env: &mut E,
    mut expert: impl FnMut(&mut E) -> Vec<f32>,
    seed: u64,
    max_steps: usize,
    c_vla: usize,
) -> Result<DaggerRollout, crate::Error> {
    use crate::Error;
    let (h, da) = (vla.cfg.horizon, vla.cfg.action_dim);
    let k = c_vla.clamp(1, h);
    let (mut obs, info) =
        env.reset(seed, &ResetOptions::default()).map_err(|e| Error::Rollout(format!("reset: {e}")))?;
    let mut stages = info.stages;
    let mut frames = Vec::new();
    let mut queue: Vec<f32> = Vec::new();
    let mut next = 0;
    for _ in 0..max_steps {
        let images = frames_of(&obs.images, &vla.cfg.cameras, vla.cfg.image_size)?;
        if next * da >= queue.len() {
            let prefix = vla.prefix_tokens(&vla.prefix_input(&images, &obs.instruction, &obs.proprio));
            queue = vla.decode(prefix, seed ^ obs.t);
            queue.truncate(k * da);
            next = 0;
        }
        let label = expert(env);
        if label.len() != da {
            return Err(Error::Mismatch(format!(
                "the expert gave {} action values, the generalist acts in {da}",
                label.len()
            )));
        }
        frames.push(DemoFrame { images, state: obs.proprio.clone(), action: label });
        let action = queue[next * da..(next + 1) * da].to_vec();
        next += 1;
        let st = env.step(&action).map_err(|e| Error::Rollout(format!("step: {e}")))?;
        stages = stages.union(st.info.stages);
        obs = st.observation;
        if st.terminated || st.truncated {
            break;
        }
    }
    Ok(DaggerRollout { episode: DemoEpisode { task: obs.instruction, frames }, success: stages.success })
}
