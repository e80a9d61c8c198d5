//! DAgger rounds of stage 1 (Ross et al., 2011): the trained generalist drives the simulator, the scripted expert
//! labels every state it visits, and the generalist is fine-tuned on the demonstrations plus those labelled
//! rollouts.
//!
//! Why: behaviour cloning on expert demonstrations (DART-perturbed or not) only sees states near the expert's own
//! paths. The chunked generalist executes C_VLA actions open loop, overshoots by a few centimetres and lands in
//! states no demonstration covers, where it regresses to the mean motion. DAgger changes the *demonstrations*, in
//! every phase alike, not the policy: the generalist gets no help aimed at the critical phases, which stay the
//! specialists' part of the comparison.

use anyhow::Context;
use indicatif::ProgressBar;
use routerlt_learn::vla::{DemoSet, Vla, dagger_rollout};
use routerlt_sim::SimConfig;
use serde::Serialize;

/// Budget of the DAgger rounds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DaggerConfig {
    /// Embedded task the rollouts run on.
    pub task: routerlt_sim::Task,
    /// Rollouts per round.
    pub episodes: usize,
    /// Steps per rollout at most (the expert finishes pick-place in ≈ 90).
    pub max_steps: usize,
    /// Actions of each proposal executed before the next one (the deployment's C_VLA).
    pub c_vla: usize,
    /// Camera size of the simulator (frames are resized to the generalist's input size).
    pub image_size: u32,
    /// First episode seed; round r uses `seed_base + r·episodes …`.
    pub seed_base: u64,
}

/// What one round collected.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RoundStats {
    /// Round index.
    pub round: usize,
    /// Rollouts.
    pub episodes: usize,
    /// Labelled frames added.
    pub frames: usize,
    /// Rollouts the generalist itself completed (its success before this round's fine-tuning).
    pub successes: usize,
}

/// Roll the generalist out `cfg.episodes` times, label every visited state with the noise-free expert and append
/// the labelled episodes (failed ones included: those are the states cloning never saw) to `set`.
pub fn collect_round(
    vla: &Vla,
    cfg: &DaggerConfig,
    round: usize,
    set: &mut DemoSet,
    bar: &ProgressBar,
) -> anyhow::Result<RoundStats> {
    let sim = SimConfig { image_size: cfg.image_size, expert_noise: 0.0, ..SimConfig::default() };
    let mut env = cfg.task.make_env(&sim).with_context(|| format!("DAgger: building the `{}` env", cfg.task))?;
    let mut stats = RoundStats { round, episodes: cfg.episodes, frames: 0, successes: 0 };
    bar.set_length(cfg.episodes as u64);
    bar.set_position(0);
    for i in 0..cfg.episodes {
        let seed = cfg.seed_base + (round * cfg.episodes + i) as u64;
        let r = dagger_rollout(vla, env.as_mut(), |e| e.expert_action(), seed, cfg.max_steps, cfg.c_vla)
            .map_err(|e| anyhow::anyhow!("DAgger rollout (seed {seed}): {e}"))?;
        stats.successes += usize::from(r.success);
        stats.frames += r.episode.frames.len();
        set.push(r.episode).map_err(|e| anyhow::anyhow!("DAgger: {e}"))?;
        bar.inc(1);
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use routerlt_core::ResetOptions;
    use routerlt_learn::tokenizer::Tokenizer;
    use routerlt_learn::vla::{ActionHead, Profile, VlaTrainConfig, config_for, profile_sizes, train_vla};
    use routerlt_learn::vla::{DemoEpisode, DemoFrame, frames_of};

    /// A barely trained tiny generalist and the one expert episode it was cloned from.
    fn tiny_vla() -> (Vla, DemoSet) {
        let size = profile_sizes(Profile::Tiny).0;
        let mut env =
            routerlt_sim::make_env("pick-place", &SimConfig { image_size: 32, ..SimConfig::default() }).unwrap();
        let spec = env.spec().clone();
        let cams: Vec<String> = spec.cameras.iter().map(|c| c.name.clone()).collect();
        let mut set = DemoSet::new(cams.clone(), size, spec.proprio_dim, spec.action_dim);
        let (mut obs, _) = env.reset(3, &ResetOptions::default()).unwrap();
        let mut frames = Vec::new();
        for _ in 0..12 {
            let a = env.expert_action();
            frames.push(DemoFrame {
                images: frames_of(&obs.images, &cams, size).unwrap(),
                state: obs.proprio,
                action: a.clone(),
            });
            obs = env.step(&a).unwrap().observation;
        }
        set.push(DemoEpisode { task: obs.instruction, frames }).unwrap();
        let tok = Tokenizer::build(set.tasks(), None);
        let cfg = config_for(&set, &tok, Profile::Tiny, ActionHead::Regression, 8);
        let tc = VlaTrainConfig { steps: 2, batch_size: 4, lr: 1e-3, seed: 0, grad_shards: 1 };
        (train_vla(cfg, tok, &set, None, &tc, &routerlt_learn::default_device(), |_, _| {}).unwrap().vla, set)
    }

    #[test]
    fn a_round_appends_one_expert_labelled_episode_per_rollout_deterministically() {
        let (vla, set) = tiny_vla();
        let cfg = DaggerConfig {
            task: routerlt_sim::Task::PickPlace,
            episodes: 2,
            max_steps: 15,
            c_vla: 4,
            image_size: 32,
            seed_base: 77,
        };
        let bar = ProgressBar::hidden();
        let mut a = set.clone();
        let stats = collect_round(&vla, &cfg, 0, &mut a, &bar).unwrap();
        assert_eq!(a.episodes.len(), set.episodes.len() + 2);
        assert_eq!(stats.frames, a.num_frames() - set.num_frames());
        assert!(stats.frames > 0 && stats.frames <= 2 * cfg.max_steps);
        for f in a.episodes[1..].iter().flat_map(|e| &e.frames) {
            assert!(f.action.iter().all(|x| (-1.0..=1.0).contains(x)), "expert labels are clamped actions");
            assert_eq!(f.state.len(), vla.cfg.proprio_dim);
        }
        let mut b = set.clone();
        collect_round(&vla, &cfg, 0, &mut b, &bar).unwrap();
        let labels = |s: &DemoSet| {
            s.episodes.iter().flat_map(|e| e.frames.iter().map(|f| f.action.clone())).collect::<Vec<_>>()
        };
        assert_eq!(labels(&a), labels(&b), "same seeds, same rollouts, same labels");
        let mut c = set.clone();
        collect_round(&vla, &cfg, 1, &mut c, &bar).unwrap();
        assert_ne!(labels(&a), labels(&c), "round 1 rolls out on other seeds");
    }
}
