//! The specialist design table's upper-bound learner (issue 18): the same learner with the target's pose relative
//! to the TCP appended to its input, to show whether z_t or the learner limits a specialist's gain.
//!
//! The pose reaches the specialist as extra components of q_t, the one input `Specialist::act` already has besides
//! z_t and ã_t, so neither core's runtime contract nor the learner changes: [`PoseInProprio`] appends
//! [`Task::pose_error`] to every observation's proprioception, and [`ProprioPrefix`] hands the generalist the
//! proprioception it was trained on. The router never sees the pose (it reads z_t only), and z_t is unchanged
//! because the generalist's prefix pass reads the stripped observation. Both wrap borrowed controllers, so they are
//! put around an episode's env and generalist where the episode runs (the trainer, `Components::run_episode`).

use routerlt_core::{
    ActionChunk, ControllerError, Encoding, Env, EnvError, EnvSpec, Generalist, GeneralistSpec, Observation,
    ResetOptions, Step, StepInfo,
};
use routerlt_learn::specialist::config::PRIVILEGED_POSE_DIM;
use routerlt_sim::Task;
use routerlt_sim::pick_place::POSE_ERROR_DIM;

// The learner's config counts the env's pose values; both crates must mean the same width.
const _: () = assert!(PRIVILEGED_POSE_DIM == POSE_ERROR_DIM);

/// An env whose q_t ends with the target pose relative to the TCP ([`Task::pose_error`] of each step's info).
pub struct PoseInProprio<'a> {
    inner: &'a mut dyn Env,
    task: Task,
    spec: EnvSpec,
}

impl<'a> PoseInProprio<'a> {
    /// Wrap `inner`, an env of `task`; refused for a task without a pose in `info.state`.
    pub fn new(inner: &'a mut dyn Env, task: Task) -> Result<Self, EnvError> {
        if !task.exposes_pose() {
            return Err(EnvError::BadOption(format!(
                "privileged pose: {task} exposes no target pose in info.state (pick-place does)"
            )));
        }
        let mut spec = inner.spec().clone();
        spec.proprio_dim += POSE_ERROR_DIM;
        Ok(Self { inner, task, spec })
    }

    fn append(&self, obs: &mut Observation, info: &StepInfo) -> Result<(), EnvError> {
        let e = self.task.pose_error(info).ok_or_else(|| {
            EnvError::Backend(format!(
                "privileged pose: step {} of {} has no target pose in info.state",
                obs.t, self.task
            ))
        })?;
        obs.proprio.extend_from_slice(&e);
        Ok(())
    }
}

impl Env for PoseInProprio<'_> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        let (mut obs, info) = self.inner.reset(seed, options)?;
        self.append(&mut obs, &info)?;
        Ok((obs, info))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        let mut step = self.inner.step(action)?;
        self.append(&mut step.observation, &step.info)?;
        Ok(step)
    }
}

/// A generalist that reads the first `proprio_dim` components of q_t, i.e. the q_t it was trained on, from an
/// observation of a [`PoseInProprio`] env.
pub struct ProprioPrefix<'a> {
    inner: &'a mut dyn Generalist,
    proprio_dim: usize,
    obs: Observation,
}

impl<'a> ProprioPrefix<'a> {
    /// Wrap `inner`, trained on q_t of `proprio_dim` values.
    pub fn new(inner: &'a mut dyn Generalist, proprio_dim: usize) -> Self {
        let obs = Observation { t: 0, images: Vec::new(), proprio: Vec::new(), instruction: String::new() };
        Self { inner, proprio_dim, obs }
    }

    /// `obs` with q_t cut to the generalist's width (the copy is reused: the images dominate its size).
    fn stripped(&mut self, obs: &Observation) -> Result<(), ControllerError> {
        if obs.proprio.len() < self.proprio_dim {
            return Err(ControllerError::Shape {
                what: "generalist proprio (privileged pose)",
                expected: format!("at least {} values", self.proprio_dim),
                got: format!("{}", obs.proprio.len()),
            });
        }
        self.obs.t = obs.t;
        self.obs.images.clone_from(&obs.images);
        self.obs.proprio.clear();
        self.obs.proprio.extend_from_slice(&obs.proprio[..self.proprio_dim]);
        self.obs.instruction.clone_from(&obs.instruction);
        Ok(())
    }
}

impl Generalist for ProprioPrefix<'_> {
    fn spec(&self) -> GeneralistSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: u64) {
        self.inner.reset(seed);
    }

    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        self.stripped(obs)?;
        self.inner.encode(&self.obs, out)
    }

    fn propose(
        &mut self,
        obs: &Observation,
        encoding: &Encoding,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        self.stripped(obs)?;
        self.inner.propose(&self.obs, encoding, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records the proprioception it was handed.
    struct Seen(Vec<usize>);

    impl Generalist for Seen {
        fn spec(&self) -> GeneralistSpec {
            GeneralistSpec { horizon: 1, action_dim: 7, latent_dim: 1 }
        }
        fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
            self.0.push(obs.proprio.len());
            out.z = vec![0.0];
            Ok(())
        }
        fn propose(
            &mut self,
            obs: &Observation,
            _: &Encoding,
            out: &mut ActionChunk,
        ) -> Result<(), ControllerError> {
            self.0.push(obs.proprio.len());
            *out = ActionChunk::new(7, vec![0.0; 7]).unwrap();
            Ok(())
        }
    }

    #[test]
    fn the_env_appends_the_pose_and_the_generalist_reads_the_q_it_was_trained_on() {
        let sim = routerlt_sim::SimConfig { image_size: 8, ..Default::default() };
        let mut raw = Task::PickPlace.make_env(&sim).unwrap();
        let base = raw.spec().proprio_dim;
        let (plain, info) = raw.reset(5, &ResetOptions::default()).unwrap();
        let want = Task::PickPlace.pose_error(&info).unwrap();
        let mut env = PoseInProprio::new(raw.as_mut(), Task::PickPlace).unwrap();
        assert_eq!(env.spec().proprio_dim, base + POSE_ERROR_DIM);
        let (obs, _) = env.reset(5, &ResetOptions::default()).unwrap();
        assert_eq!(obs.proprio[..base], plain.proprio[..]);
        assert_eq!(obs.proprio[base..], want[..]);
        let step = env.step(&[0.0; 7]).unwrap();
        assert_eq!(step.observation.proprio.len(), base + POSE_ERROR_DIM);

        let mut inner = Seen(Vec::new());
        let mut g = ProprioPrefix::new(&mut inner, base);
        let mut enc = Encoding::default();
        g.encode(&obs, &mut enc).unwrap();
        g.propose(&obs, &enc, &mut ActionChunk::empty(7)).unwrap();
        // Shorter than the generalist's own q_t is a shape error, not a silent pad.
        let mut short = obs.clone();
        short.proprio.truncate(base - 1);
        assert!(matches!(g.encode(&short, &mut enc), Err(ControllerError::Shape { .. })));
        assert_eq!(inner.0, vec![base, base]);
    }

    #[test]
    fn a_task_without_a_pose_is_refused_by_name() {
        let sim = routerlt_sim::SimConfig { image_size: 8, ..Default::default() };
        let mut raw = Task::CableInsertion.make_env(&sim).unwrap();
        let e = PoseInProprio::new(raw.as_mut(), Task::CableInsertion).err().unwrap().to_string();
        assert!(e.contains("cable-insertion") && e.contains("pose"), "{e}");
    }
}
