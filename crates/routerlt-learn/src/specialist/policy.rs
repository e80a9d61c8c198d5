//! The deployable specialist: the actor's mean μ(z, q, ã) as a [`routerlt_core::Specialist`], saved and loaded
//! as `RUN/specialist-<phase>/` (`model.safetensors` + `config.json`, kind `"specialist"`). Under
//! `select_candidates` the same file also holds the twin critics (tensors under `critic.`), which re-rank the
//! executed chunk ([`super::select`]).

use super::config::SpecialistConfig;
use super::learner::{denormalise_chunk, normalise_chunk};
use super::nets::{Actor, TwinCritic};
use super::select::CriticSelect;
use crate::checkpoint::{self, CheckpointError};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use routerlt_core::{ActionChunk, ControllerError, Specialist};
use std::path::Path;

/// The checkpoint kind of a specialist folder.
pub const KIND: &str = "specialist";

/// π_k at deployment: the deterministic mean action chunk (no exploration noise).
pub struct RlSpecialist {
    cfg: SpecialistConfig,
    actor: Actor,
    /// The critics and the candidate set, under `select_candidates`.
    select: Option<(TwinCritic, CriticSelect)>,
    device: Device,
    input: Vec<f32>,
}

/// Prefix of the critics' tensors in `model.safetensors`.
const CRITIC_PREFIX: &str = "critic";

impl RlSpecialist {
    /// Wrap an (inference) actor with its config (a config with `select_candidates` needs
    /// [`Self::with_critic`] before it acts).
    pub fn new(cfg: SpecialistConfig, actor: Actor) -> Self {
        let actor = actor.valid();
        let device = actor.device();
        Self { actor, cfg, device, select: None, input: Vec::new() }
    }

    /// Attach the critics that re-rank the chunk under `select_candidates` (ignored when it is 0).
    pub fn with_critic(mut self, critic: TwinCritic) -> Self {
        self.select = CriticSelect::of(&self.cfg).map(|s| (critic.valid(), s));
        self
    }

    /// The configuration.
    pub fn config(&self) -> &SpecialistConfig {
        &self.cfg
    }

    /// Write `dir` atomically (config + actor weights).
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        let mut tensors = checkpoint::module_to_tensors(&self.actor);
        match &self.select {
            Some((critic, _)) => tensors.extend_prefixed(CRITIC_PREFIX, checkpoint::module_to_tensors(critic)),
            None if self.cfg.select_candidates > 0 => {
                return Err(CheckpointError::Config {
                    path: dir.join("config.json"),
                    message: "select_candidates is set but the specialist has no critics to save".into(),
                });
            }
            None => {}
        }
        checkpoint::save(dir, KIND, &self.cfg, &tensors, &[])
    }

    /// Load `dir` onto the inference `device`; the config is validated and every actor tensor must be present
    /// with its shape.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, CheckpointError> {
        let ckpt = checkpoint::load::<SpecialistConfig>(dir, KIND)?;
        ckpt.config
            .validate()
            .map_err(|e| CheckpointError::Config { path: dir.join("config.json"), message: e.to_string() })?;
        let plain = device.clone().without_autodiff();
        let mut tensors = ckpt.tensors;
        let critic = if ckpt.config.select_candidates > 0 {
            let critic = tensors.split_prefixed(CRITIC_PREFIX);
            Some(checkpoint::load_module(TwinCritic::skeleton(&ckpt.config, &plain), &critic, &ckpt.weights_path)?)
        } else {
            None
        };
        let actor = checkpoint::load_module(Actor::skeleton(&ckpt.config, &plain), &tensors, &ckpt.weights_path)?;
        let me = Self::new(ckpt.config, actor);
        Ok(match critic {
            Some(c) => me.with_critic(c),
            None => me,
        })
    }
}

impl Specialist for RlSpecialist {
    fn chunk_len(&self) -> usize {
        self.cfg.chunk_len
    }

    fn act(
        &mut self,
        z: &[f32],
        proprio: &[f32],
        reference: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        let cfg = &self.cfg;
        if z.len() != cfg.latent_dim || proprio.len() != cfg.proprio_dim {
            return Err(ControllerError::Shape {
                what: "specialist z / q",
                expected: format!("{} / {} values", cfg.latent_dim, cfg.proprio_dim),
                got: format!("{} / {}", z.len(), proprio.len()),
            });
        }
        if reference.action_dim() != cfg.action_dim || reference.len() < cfg.chunk_len {
            return Err(ControllerError::Shape {
                what: "specialist reference",
                expected: format!("≥ {} rows × {}", cfg.chunk_len, cfg.action_dim),
                got: format!("{} × {}", reference.len(), reference.action_dim()),
            });
        }
        if !z.iter().chain(proprio).all(|v| v.is_finite()) || !reference.is_finite() {
            return Err(ControllerError::NonFinite { what: "specialist input" });
        }
        self.input.clear();
        self.input.extend_from_slice(z);
        self.input.extend_from_slice(proprio);
        let s = Tensor::<2>::from_data(TensorData::new(self.input.clone(), [1, cfg.state_dim()]), &self.device);
        let r_norm = normalise_chunk(&reference.as_slice()[..cfg.chunk_dim()], cfg);
        let r = Tensor::<2>::from_data(TensorData::new(r_norm.clone(), [1, cfg.chunk_dim()]), &self.device);
        let residual = cfg.residual_bound.map(|b| (b, r.clone()));
        let mu = self
            .actor
            .mean(s, r, residual)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| ControllerError::Backend(format!("specialist: {e:?}")))?;
        let mu = match (&self.select, cfg.select_candidates) {
            (Some((critic, select)), _) => select.choose(critic, &self.device, &self.input, &mu, &r_norm),
            (None, 0) => mu,
            (None, _) => {
                return Err(ControllerError::Backend("specialist: re-ranking configured without critics".into()));
            }
        };
        let chunk = denormalise_chunk(&mu, cfg);
        if chunk.iter().any(|v| !v.is_finite()) {
            return Err(ControllerError::NonFinite { what: "specialist action" });
        }
        *out = ActionChunk::new(cfg.action_dim, chunk).ok_or_else(|| ControllerError::Shape {
            what: "specialist chunk",
            expected: format!("a multiple of {} values", cfg.action_dim),
            got: "another length".into(),
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::default_device;
    use crate::specialist::Learner;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn save_load_round_trip_acts_identically_and_rejects_bad_input() {
        let mut cfg = SpecialistConfig::new(3, 2, 2, vec![-1.0, -2.0], vec![1.0, 2.0]);
        cfg.actor_hidden = vec![8];
        cfg.critic_hidden = vec![8];
        let mut learner = Learner::new(cfg.clone(), &default_device()).unwrap();
        let mut a = RlSpecialist::new(cfg.clone(), learner.actor_snapshot());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("specialist-pickup");
        a.save(&p).unwrap();
        let mut b = RlSpecialist::load(&p, &default_device()).unwrap();
        let reference = ActionChunk::new(2, vec![0.1, 0.5, -0.2, 1.0, 0.0, 0.0]).unwrap();
        let (mut oa, mut ob) = (ActionChunk::empty(2), ActionChunk::empty(2));
        a.act(&[0.1, 0.2, 0.3], &[0.0, 1.0], &reference, &mut oa).unwrap();
        b.act(&[0.1, 0.2, 0.3], &[0.0, 1.0], &reference, &mut ob).unwrap();
        assert_eq!(oa, ob);
        assert_eq!(oa.len(), 2);
        // Within bounds (tanh-squashed mean).
        assert!(oa.as_slice().chunks(2).all(|r| r[0].abs() <= 1.0 && r[1].abs() <= 2.0));
        // Equal to the learner's own mean action.
        assert_eq!(learner.act_mean(&[0.1, 0.2, 0.3, 0.0, 1.0], &reference.as_slice()[..4]), oa.as_slice());
        assert!(a.act(&[0.1], &[0.0, 1.0], &reference, &mut oa).is_err());
        assert!(a.act(&[0.1, 0.2, f32::NAN], &[0.0, 1.0], &reference, &mut oa).is_err());
        // A checkpoint of another shape is rejected, naming the tensor's file.
        let mut other = cfg.clone();
        other.actor_hidden = vec![4];
        let c = RlSpecialist::new(
            other.clone(),
            Actor::new(&other, &mut ChaCha8Rng::seed_from_u64(1), &default_device()),
        );
        c.save(&p).unwrap();
        let tensors = crate::checkpoint::load::<SpecialistConfig>(&p, KIND).unwrap().tensors;
        checkpoint::save(&p, KIND, &cfg, &tensors, &[]).unwrap();
        let e = RlSpecialist::load(&p, &default_device()).err().unwrap().to_string();
        assert!(e.contains("model.safetensors"), "{e}");
    }

    #[test]
    fn a_reranking_specialist_saves_its_critics_and_acts_as_the_learner_validated_it() {
        let mut cfg = SpecialistConfig::new(3, 2, 2, vec![-1.0, -2.0], vec![1.0, 2.0]);
        cfg.actor_hidden = vec![8];
        cfg.critic_hidden = vec![8];
        cfg.select_candidates = 8;
        let mut learner = Learner::new(cfg.clone(), &default_device()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("specialist-pickup");
        // Without its critics a re-ranking specialist is refused, on save and on acting.
        let mut bare = RlSpecialist::new(cfg.clone(), learner.actor_snapshot());
        assert!(bare.save(&p).unwrap_err().to_string().contains("select_candidates"));
        let reference = ActionChunk::new(2, vec![0.1, 0.5, -0.2, 1.0]).unwrap();
        let mut out = ActionChunk::empty(2);
        assert!(bare.act(&[0.1, 0.2, 0.3], &[0.0, 1.0], &reference, &mut out).is_err());
        let a = RlSpecialist::new(cfg.clone(), learner.actor_snapshot()).with_critic(learner.critic_snapshot());
        a.save(&p).unwrap();
        let mut b = RlSpecialist::load(&p, &default_device()).unwrap();
        for (z, q) in [([0.1, 0.2, 0.3], [0.0, 1.0]), ([-0.5, 0.9, 0.0], [0.3, -1.0])] {
            let s: Vec<f32> = z.iter().chain(&q).copied().collect();
            b.act(&z, &q, &reference, &mut out).unwrap();
            assert_eq!(out.as_slice(), learner.act_deployed(&s, reference.as_slice()), "deployed = validated");
            let cands = CriticSelect::of(&cfg).unwrap().candidates(
                &normalise_chunk(&learner.act_mean(&s, reference.as_slice()), &cfg),
                &normalise_chunk(reference.as_slice(), &cfg),
            );
            let chosen = normalise_chunk(out.as_slice(), &cfg);
            assert!(
                cands.chunks(4).any(|c| c.iter().zip(&chosen).all(|(x, y)| (x - y).abs() < 1e-5)),
                "the executed chunk is one of the candidates"
            );
        }
        // A file without the critics is named as incomplete.
        let actor_only = crate::checkpoint::module_to_tensors(&learner.actor_snapshot());
        checkpoint::save(&p, KIND, &cfg, &actor_only, &[]).unwrap();
        let e = RlSpecialist::load(&p, &default_device()).err().unwrap().to_string();
        assert!(e.contains("model.safetensors"), "{e}");
    }
}
