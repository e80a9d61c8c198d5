//! `routerlt train specialist`: the flags of stage 3; the stage itself is [`routerlt::pipeline::train::specialist`].

use routerlt::pipeline::train::specialist::SpecialistStage;
use std::path::PathBuf;

/// Arguments of this command.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Embedded task: pick-place or cable-insertion.
    #[arg(long)]
    pub task: routerlt_sim::Task,
    /// The specialist's privileged phase (pickup; insertion on cable-insertion).
    #[arg(long)]
    pub phase: String,
    /// Run directory (holds vla/ and encoder/).
    #[arg(long)]
    pub run: PathBuf,
    /// Online episodes.
    #[arg(long, value_parser = crate::cmd::bounded::<u32>(1, 1_000_000), default_value_t = 200)]
    pub episodes: u32,
    /// Warm-up episodes executing the VLA reference (offline data).
    #[arg(long, default_value_t = 20)]
    pub warmup_episodes: u32,
    /// Demonstrations (a LeRobot dataset written by `routerlt demos`) whose phase windows join the offline
    /// buffer, with z_t and the reference recomputed by the frozen generalist for every anchor.
    #[arg(long)]
    pub offline_demos: Option<PathBuf>,
    /// At most this many demonstrations from `--offline-demos`.
    #[arg(long, default_value_t = 300)]
    pub offline_demo_episodes: usize,
    /// Offline critic updates before online fine-tuning.
    #[arg(long, default_value_t = 2_000)]
    pub offline_updates: u32,
    /// UTD: critic updates per stored owned transition, all through the online phase (RLT: 5).
    #[arg(long, default_value_t = 5.0)]
    pub utd: f64,
    /// A total of online critic updates spread over the episodes instead of a ratio (the full-trajectory
    /// ablation gets the phase specialist's total: the same update budget).
    #[arg(long)]
    pub update_budget: Option<u64>,
    /// Online updates begin once the offline and online buffers hold this many transitions.
    #[arg(long, value_parser = crate::cmd::bounded::<usize>(1, 10_000_000), default_value_t = 256)]
    pub min_buffer: usize,
    /// Online transitions before each batch takes its configured online share (1 − --offline-fraction); until
    /// then batches sample every stored transition uniformly. 0: the configured share from the first one.
    #[arg(long, value_parser = crate::cmd::bounded::<usize>(0, 10_000_000), default_value_t = 0)]
    pub online_mix_min: usize,
    /// T_own: warm-up and online episodes end (truncated, the last window bootstraps) once the specialist has
    /// owned this many steps; validation runs to the end. Unset: every episode runs to phase exit or the time
    /// limit.
    #[arg(long, value_parser = crate::cmd::bounded::<u32>(1, 1_000_000))]
    pub owned_step_limit: Option<u32>,
    /// Validate the deterministic actor every N online updates (and after the offline fit and at the end); the
    /// deployed actor is the best point. 0: only those two.
    #[arg(long, default_value_t = 4_000)]
    pub eval_every: u64,
    /// Validation episodes per point, from fixed training-validation reset seeds (0: no validation, the final
    /// actor is deployed).
    #[arg(long, default_value_t = 20)]
    pub eval_episodes: u32,
    /// Fraction of each batch drawn from the offline buffer.
    #[arg(long, default_value_t = 0.5)]
    pub offline_fraction: f32,
    /// C, the specialist chunk length (default: the task protocol's, as evaluation deploys it).
    #[arg(long, value_parser = crate::cmd::bounded::<usize>(1, 1024))]
    pub chunk: Option<usize>,
    /// Δ_b, the transition anchor stride.
    #[arg(long, value_parser = crate::cmd::bounded::<usize>(1, 1024), default_value_t = 2)]
    pub anchor_stride: usize,
    /// C_VLA, actions queued per generalist proposal (default: the task protocol's).
    #[arg(long)]
    pub c_vla: Option<usize>,
    /// Δ_r, the router query interval (default: the task protocol's).
    #[arg(long)]
    pub delta_r: Option<usize>,
    /// Hidden width of the 2-layer actor and critics.
    #[arg(long, value_parser = crate::cmd::bounded::<usize>(1, routerlt_learn::limits::MAX_WIDTH as u64), default_value_t = 256)]
    pub hidden: usize,
    /// Mini-batch size.
    #[arg(long, value_parser = crate::cmd::bounded::<usize>(1, routerlt_learn::limits::MAX_BATCH as u64), default_value_t = 256)]
    pub batch: usize,
    /// Checkpoint every N critic updates (checked at episode ends).
    #[arg(long, default_value_t = 1_000)]
    pub checkpoint_every: u64,
    /// Full-trajectory ablation: the RL policy owns every step, task-success reward.
    #[arg(long)]
    pub full_trajectory: bool,
    /// λ_Δ, weight of the temporal-smoothness penalty L_Δ (the paper: 25 for the cable pickup π_1, else 0).
    #[arg(long, default_value_t = 0.0)]
    pub lambda_delta: f32,
    /// Multiplies the λ_Q(n) schedule (0: the actor only imitates the reference — a diagnostic that the
    /// specialist machinery reproduces its reference at chunk length C).
    #[arg(long, default_value_t = 1.0)]
    pub lambda_q_scale: f32,
    /// σ of the actor's fixed Gaussian, normalized action units.
    #[arg(long)]
    pub action_std: Option<f32>,
    /// p_drop, the probability that the actor's reference input is zeroed in an update, in [0, 1]
    /// (default 0.5, RLT's).
    #[arg(long)]
    pub ref_dropout: Option<f32>,
    /// Pay the phase exit only when the gripper holds the item within this many mm of its centre along the
    /// item's y axis, read from the env's privileged state (beyond the paper; cable's pickup). Default: every exit.
    #[arg(long)]
    pub exit_grasp_tolerance_mm: Option<f32>,
    /// Pay the phase exit only once the generalist has then carried the item through the next phase (cable's
    /// pickup: to the fixture); the episode goes on under the generalist until that phase ends. Beyond the paper;
    /// default: every exit pays.
    #[arg(long)]
    pub exit_carried: bool,
    /// Residual actor with |δ| ≤ B in normalized units (â = ã + δ); default: the direct actor.
    #[arg(long)]
    pub residual_bound: Option<f32>,
    /// Action components L_Δ penalizes, e.g. `0,1,2,3,4,5` (the arm; default: all).
    #[arg(long, value_delimiter = ',')]
    pub lambda_delta_dims: Vec<usize>,
    /// TD3+BC-style Q-scale normalization of the actor's Q term.
    #[arg(long)]
    pub q_normalize: bool,
    /// Take the actor's loss over the offline rows of each batch only; the critics still learn from every row
    /// (a diagnostic of where online data enters the actor).
    #[arg(long)]
    pub actor_offline_only: bool,
    /// Re-rank the deployed chunk with the critics: execute the best by min(Q_1, Q_2) of N candidates (the actor's
    /// mean, the reference, and N − 2 fixed σ-sized perturbations of the mean); validation scores the same
    /// behaviour, and the deployed folder holds the critics. Beyond the paper; default 0 (off).
    #[arg(long, default_value_t = 0)]
    pub select_candidates: usize,
    /// Exploration σ per action component, normalized units, e.g. `0.1,0.1,0.1,0.1,0.1,0.1,0.5` (a wider σ on
    /// the gripper lets the learner try other close times); default: `--action-std` for every component.
    #[arg(long, value_delimiter = ',')]
    pub action_std_dims: Vec<f32>,
    /// Weights of the deviation penalty ‖â − ã‖² per action component, e.g. `1,1,1,1,1,1,0.1` (a light anchor on
    /// the gripper lets the actor overrule the reference's close); default: 1 for every component.
    #[arg(long, value_delimiter = ',')]
    pub lambda_ref_weights: Vec<f32>,
    /// Clip the critic's TD target to `LOW,HIGH`, the returns the reward can produce (a phase specialist: `0,1`);
    /// default: unclipped.
    #[arg(long, value_delimiter = ',')]
    pub target_clip: Vec<f32>,
    /// The design table's upper-bound learner: q_t also holds the target's pose relative to the TCP, read from the
    /// simulator (pick-place; warm-up rollouts only, no --offline-demos). Only `eval --method oracle-rlt` runs it.
    #[arg(long)]
    pub privileged_pose: bool,
    /// Start the warm-up, online and validation episodes (all of them, or the `--entry-state-fraction` share) from
    /// the env's standardized entry state of this phase (reset option `entry_state`, e.g. `insertion`) instead of a
    /// full reset: phase-local practice for a phase the generalist rarely reaches on its own (cable insertion: 7 %
    /// of full episodes get to the fixture).
    #[arg(long)]
    pub entry_state: Option<String>,
    /// With --entry-state: the share of warm-up, online and validation episodes (spread evenly) that start from
    /// it; the others start from a full reset and the generalist hands the phase over in its own state (cable's
    /// π₂: practice from off-centre grasps too). Default: every episode. Beyond the paper.
    #[arg(long)]
    pub entry_state_fraction: Option<f32>,
    /// Task variants taken in turn, episode by episode (pick-place: target items, e.g. `--item "tomato
    /// sauce,butter,chocolate pudding"`); default: the env's choice per seed.
    #[arg(long, value_delimiter = ',')]
    pub item: Vec<String>,
    /// Continue from the last checkpoint in RUN/specialist-<phase>.train/ (refused when a training argument
    /// differs).
    #[arg(long)]
    pub resume: bool,
    /// Start over even though RUN/specialist-<phase>.train/ holds an earlier run's state (it is replaced).
    #[arg(long)]
    pub force: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl From<Args> for SpecialistStage {
    fn from(a: Args) -> Self {
        Self {
            task: a.task,
            phase: a.phase,
            run: a.run,
            episodes: a.episodes,
            warmup_episodes: a.warmup_episodes,
            offline_demos: a.offline_demos,
            offline_demo_episodes: a.offline_demo_episodes,
            offline_updates: a.offline_updates,
            utd: a.utd,
            update_budget: a.update_budget,
            min_buffer: a.min_buffer,
            online_mix_min: a.online_mix_min,
            owned_step_limit: a.owned_step_limit,
            eval_every: a.eval_every,
            eval_episodes: a.eval_episodes,
            offline_fraction: a.offline_fraction,
            chunk: a.chunk,
            anchor_stride: a.anchor_stride,
            c_vla: a.c_vla,
            delta_r: a.delta_r,
            hidden: a.hidden,
            batch: a.batch,
            checkpoint_every: a.checkpoint_every,
            full_trajectory: a.full_trajectory,
            lambda_delta: a.lambda_delta,
            lambda_q_scale: a.lambda_q_scale,
            action_std: a.action_std,
            ref_dropout: a.ref_dropout,
            exit_grasp_tolerance_mm: a.exit_grasp_tolerance_mm,
            exit_carried: a.exit_carried,
            residual_bound: a.residual_bound,
            lambda_delta_dims: a.lambda_delta_dims,
            q_normalize: a.q_normalize,
            actor_offline_only: a.actor_offline_only,
            select_candidates: a.select_candidates,
            action_std_dims: a.action_std_dims,
            lambda_ref_weights: a.lambda_ref_weights,
            target_clip: a.target_clip,
            privileged_pose: a.privileged_pose,
            entry_state: a.entry_state,
            entry_state_fraction: a.entry_state_fraction,
            item: a.item,
            resume: a.resume,
            force: a.force,
            seed: a.seed,
        }
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    routerlt::pipeline::train::specialist::run(&args.into())
}

#[cfg(test)]
mod tests {
    use clap::Parser;
    use routerlt::pipeline::train::specialist::{SpecialistStage, dataset_phase, trainer_config};

    #[derive(clap::Parser)]
    struct Cmd {
        #[command(flatten)]
        args: super::Args,
    }

    /// The stage `train specialist --task pick-place --phase pickup --run R` plus `extra` runs.
    fn parse(extra: &[&str]) -> SpecialistStage {
        let mut argv = vec!["x", "--task", "pick-place", "--phase", "pickup", "--run", "R"];
        argv.extend_from_slice(extra);
        SpecialistStage::from(Cmd::try_parse_from(argv).unwrap().args)
    }

    #[test]
    fn the_online_mix_minimum_reaches_the_trainer_and_enters_the_stage_key_only_when_set() {
        let plain = parse(&[]);
        assert_eq!(trainer_config(&plain).online_mix_min, 0);
        assert!(serde_json::to_value(&plain).unwrap().get("online_mix_min").is_none(), "old stage keys unchanged");
        let mixed = parse(&["--online-mix-min", "2000"]);
        assert_eq!(trainer_config(&mixed).online_mix_min, 2000);
        assert_eq!(serde_json::to_value(&mixed).unwrap()["online_mix_min"], 2000);
        assert_eq!(trainer_config(&plain).owned_step_limit, None);
        assert!(
            serde_json::to_value(&plain).unwrap().get("owned_step_limit").is_none(),
            "old stage keys unchanged"
        );
        assert!(serde_json::to_value(&plain).unwrap().get("ref_dropout").is_none(), "old stage keys unchanged");
        assert_eq!(serde_json::to_value(parse(&["--ref-dropout", "0"])).unwrap()["ref_dropout"], 0.0);
        assert!(
            serde_json::to_value(&plain).unwrap().get("actor_offline_only").is_none(),
            "old stage keys unchanged"
        );
        assert_eq!(serde_json::to_value(parse(&["--actor-offline-only"])).unwrap()["actor_offline_only"], true);
        assert!(
            serde_json::to_value(&plain).unwrap().get("select_candidates").is_none(),
            "old stage keys unchanged"
        );
        assert_eq!(serde_json::to_value(parse(&["--select-candidates", "16"])).unwrap()["select_candidates"], 16);
        assert_eq!(serde_json::to_value(parse(&["--exit-carried"])).unwrap()["exit_carried"], true);
        for k in ["action_std_dims", "lambda_ref_weights", "exit_carried"] {
            assert!(serde_json::to_value(&plain).unwrap().get(k).is_none(), "old stage keys unchanged");
        }
        let g = parse(&["--action-std-dims", "0.1,0.5", "--lambda-ref-weights", "1,0.1"]);
        assert_eq!(serde_json::to_value(&g).unwrap()["lambda_ref_weights"][1], serde_json::json!(0.1f32));
        assert!(
            serde_json::to_value(&plain).unwrap().get("exit_grasp_tolerance_mm").is_none(),
            "old stage keys unchanged"
        );
        let gated = parse(&["--exit-grasp-tolerance-mm", "5"]);
        assert_eq!(serde_json::to_value(&gated).unwrap()["exit_grasp_tolerance_mm"], 5.0);
        // A negative distance is a usage error before anything loads (R holds no run).
        let bad = routerlt::pipeline::train::specialist::run(&SpecialistStage {
            exit_grasp_tolerance_mm: Some(-1.0),
            ..gated
        })
        .unwrap_err();
        assert!(bad.to_string().contains("--exit-grasp-tolerance-mm -1"), "{bad}");
        let limited = parse(&["--owned-step-limit", "60"]);
        assert_eq!(trainer_config(&limited).owned_step_limit, Some(60));
        assert_eq!(serde_json::to_value(&limited).unwrap()["owned_step_limit"], 60);
        assert!(
            Cmd::try_parse_from([
                "x",
                "--task",
                "pick-place",
                "--phase",
                "pickup",
                "--run",
                "R",
                "--owned-step-limit",
                "0"
            ])
            .is_err()
        );
        let clipped = parse(&["--target-clip", "0,1"]);
        assert_eq!(clipped.target_clip, [0.0, 1.0]);
        assert!(serde_json::to_value(&plain).unwrap().get("target_clip").is_none(), "old stage keys unchanged");
    }
    use routerlt_data::lerobot::LeRobotDataset;

    #[test]
    fn the_entry_share_reaches_the_trainer_enters_the_stage_key_only_when_set_and_needs_an_entry() {
        let plain = parse(&[]);
        assert!(
            serde_json::to_value(&plain).unwrap().get("entry_state_fraction").is_none(),
            "old stage keys unchanged"
        );
        let mix = parse(&["--entry-state", "insertion", "--entry-state-fraction", "0.5"]);
        assert_eq!(trainer_config(&mix).entry_fraction, Some(0.5));
        assert_eq!(serde_json::to_value(&mix).unwrap()["entry_state_fraction"], 0.5);
        // A share without an entry to start from is a usage error before anything loads (R holds no run).
        let bad = routerlt::pipeline::train::specialist::run(&SpecialistStage { entry_state: None, ..mix.clone() })
            .unwrap_err();
        assert!(bad.to_string().contains("--entry-state-fraction 0.5 needs --entry-state"), "{bad}");
        let bad =
            routerlt::pipeline::train::specialist::run(&SpecialistStage { entry_state_fraction: Some(2.0), ..mix })
                .unwrap_err();
        assert!(bad.to_string().contains("--entry-state-fraction 2: must be in [0, 1]"), "{bad}");
    }

    /// A cable dataset stores insertion as the shared vocabulary's index 4, not the env's 3; the window of the
    /// offline demonstrations must be looked up by name.
    #[test]
    fn offline_demo_phases_are_found_by_name() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("demos");
        let mut a = crate::cmd::demos::tests::args(dir.clone(), 1);
        a.task = routerlt_sim::Task::CableInsertion;
        routerlt::pipeline::demos::collect(&a).unwrap();
        let ds = LeRobotDataset::open(&dir).unwrap();
        assert_eq!(dataset_phase(ds.info(), &dir, "insertion", 3).unwrap(), 4);
        assert_eq!(dataset_phase(ds.info(), &dir, "pickup", 1).unwrap(), 1);
        let stored = ds.read_episode(0).unwrap().privileged_phase.unwrap();
        assert!(stored.contains(&4) && !stored.contains(&3), "cable never stores place (3): {stored:?}");
        let e = dataset_phase(ds.info(), &dir, "lift", 0).unwrap_err();
        assert!(e.downcast_ref::<routerlt::UsageError>().is_some());
        assert!(e.to_string().contains("no phase \"lift\"") && e.to_string().contains("insertion"), "{e}");
        // A dataset that declares no phase names keeps the env's indices.
        let mut info = ds.info().clone();
        info.features.get_mut("privileged_phase").unwrap().names = serde_json::Value::Null;
        assert_eq!(dataset_phase(&info, &dir, "insertion", 3).unwrap(), 3);
    }
}
