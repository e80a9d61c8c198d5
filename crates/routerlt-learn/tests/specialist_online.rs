//! Phase-local training through the core runtime, on scripted stand-ins (a 1-D "line" task with privileged
//! phases approach → pickup → transport and a constant-velocity generalist).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use routerlt_core::{
    ActionChunk, ControllerError, ControllerId, Encoding, Env, EnvError, EnvSpec, Generalist, GeneralistSpec,
    Observation, PrivilegedSelector, ResetOptions, Runtime, RuntimeConfig, StabilizerParams, StageFlags, Step,
    StepInfo,
};
use routerlt_learn::replay::{ReplayBuffer, Source, Transition};
use routerlt_learn::specialist::online::{
    EpisodeOutcome, EpisodeParts, ExitGate, Mode, PhaseTask, Store, UpdatePlan, run_phase_episode,
};
use routerlt_learn::specialist::training::{self, Budget, Scene, TrainDirs, TrainerConfig};
use routerlt_learn::specialist::{Learner, SpecialistConfig};

struct Line {
    spec: EnvSpec,
    x: f32,
    t: u64,
    /// Every reset's seed and requested entry state, in order (the start is the same either way).
    resets: Vec<(u64, Option<String>)>,
}

impl Line {
    fn new() -> Self {
        let spec = EnvSpec {
            name: "line".into(),
            action_dim: 1,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            proprio_dim: 1,
            cameras: vec![],
            phase_names: ["approach", "pickup", "transport"].map(String::from).to_vec(),
            critical_phases: vec!["pickup".into()],
            control_hz: 20.0,
            max_steps: 60,
        };
        Self { spec, x: 0.0, t: 0, resets: Vec::new() }
    }
    fn obs(&self) -> (Observation, StepInfo) {
        let phase = if self.x < 0.5 {
            0
        } else if self.x < 1.0 {
            1
        } else {
            2
        };
        let stages = StageFlags { picked: self.x >= 1.0, success: self.x >= 1.5, ..Default::default() };
        let o = Observation { t: self.t, images: vec![], proprio: vec![self.x], instruction: "go".into() };
        // The privileged state is x itself (the exit gate's test reads it as the offset's y).
        (
            o,
            StepInfo {
                privileged_phase: Some(phase),
                stages,
                state: Some(vec![f64::from(self.x)]),
                ..Default::default()
            },
        )
    }
}

impl Env for Line {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        self.resets.push((seed, options.entry_state.clone()));
        self.x = (seed % 3) as f32 * 0.05;
        self.t = 0;
        Ok(self.obs())
    }
    fn step(&mut self, a: &[f32]) -> Result<Step, EnvError> {
        self.x += 0.1 * a[0].clamp(-1.0, 1.0);
        self.t += 1;
        let (observation, info) = self.obs();
        Ok(Step { observation, reward: 0.0, terminated: info.stages.success, truncated: self.t >= 60, info })
    }
}

/// z = [x, 1]; the proposal is H = 4 rows of +0.5.
struct Slow;

impl Generalist for Slow {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: 4, action_dim: 1, latent_dim: 2 }
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        out.z = vec![obs.proprio[0], 1.0];
        out.t = obs.t;
        Ok(())
    }
    fn propose(&mut self, _: &Observation, _: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        *out = ActionChunk::repeat(&[0.5], 4);
        Ok(())
    }
}

fn setup() -> (Line, Runtime, PrivilegedSelector, Learner, PhaseTask) {
    let env = Line::new();
    let rt = Runtime::new(RuntimeConfig {
        delta_r: 1,
        c_vla: 4,
        c_spec: 2,
        window: 1,
        stride: 1,
        latent_dim: 2,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: 1,
        action_low: vec![-1.0],
        action_high: vec![1.0],
        hold_action: None,
    })
    .unwrap();
    let sel = PrivilegedSelector::from_spec(env.spec());
    let mut cfg = SpecialistConfig::new(2, 1, 2, vec![-1.0], vec![1.0]);
    cfg.actor_hidden = vec![16];
    cfg.critic_hidden = vec![16];
    cfg.batch_size = 8;
    let learner = Learner::new(cfg, &routerlt_learn::default_device()).unwrap();
    let task = PhaseTask {
        controller: ControllerId::specialist(0),
        phase: 1,
        full_trajectory: false,
        reset: ResetOptions::default(),
        owned_step_limit: None,
        exit_gate: None,
        carry: false,
    };
    (env, rt, sel, learner, task)
}

const NO_UPDATES: UpdatePlan = UpdatePlan::NONE;

/// One episode of `task` executing the VLA reference, its transitions kept as warm-up data: the outcome, the
/// transitions and the online buffer (which warm-up must leave empty).
fn reference_episode(task: &PhaseTask) -> (EpisodeOutcome, Vec<Transition>, ReplayBuffer) {
    reference_episode_under(task, &mut Slow)
}

/// [`reference_episode`] with another generalist.
fn reference_episode_under(
    task: &PhaseTask,
    generalist: &mut dyn Generalist,
) -> (EpisodeOutcome, Vec<Transition>, ReplayBuffer) {
    let (mut env, mut rt, mut sel, mut learner, _) = setup();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let offline = ReplayBuffer::new(3, 2, 1, 100);
    let mut online = ReplayBuffer::new(3, 2, 1, 100);
    let mut got: Vec<Transition> = Vec::new();
    let mut credit = 0.0;
    let out = run_phase_episode(
        EpisodeParts {
            env: &mut env,
            rt: &mut rt,
            generalist,
            selector: &mut sel,
            learner: &mut learner,
            rng: &mut rng,
            offline: &offline,
            online: &mut online,
            credit: &mut credit,
        },
        task,
        Mode::Reference,
        2,
        0,
        NO_UPDATES,
        Store::Offline,
        &mut got,
    )
    .unwrap();
    (out, got, online)
}

#[test]
fn warmup_episode_covers_exactly_the_phase_window_and_ends_at_phase_exit() {
    let (out, got, online) = reference_episode(&setup().4);
    // x: 0 → 0.5 under the VLA (10 steps of 0.05), then the pickup window 0.5 → 1.0 (10 steps).
    assert!(out.success);
    assert_eq!(out.owned_steps, 10);
    assert_eq!(out.steps, 20);
    assert!(online.is_empty(), "warm-up data goes to the offline sink only");
    // Δ_b = 2 over 10 owned steps: 5 anchors, every window of C = 2, only the last one is done with reward 1.
    assert_eq!(got.len(), 5);
    assert!(got.iter().all(|t| t.len() == 2 && t.source == Source::Offline));
    assert!(got.iter().all(|t| t.controllers.iter().all(|c| *c == ControllerId::GENERALIST)));
    assert!(got.iter().all(|t| (0.45..1.0).contains(&t.state[0])));
    let last = got.last().unwrap();
    assert!(last.done && last.rewards == vec![0.0, 1.0]);
    assert!(got[..4].iter().all(|t| !t.done && t.rewards == vec![0.0, 0.0]));
    // The reference stored is the generalist's ã_t = ã^VLA_{t,1:C}.
    assert_eq!(last.reference, vec![0.5, 0.5]);
}

#[test]
fn an_exit_the_gate_refuses_ends_the_episode_unpaid_and_one_it_accepts_pays() {
    // Line exits pickup at x ≈ 1.0; the gate reads x as the grasp's offset y.
    let offset = |s: &[f64]| Some([0.0, s[0] as f32, 0.0, 0.0]);
    let gated = |tolerance| PhaseTask { exit_gate: Some(ExitGate { tolerance, offset }), ..setup().4 };
    let (out, got, _) = reference_episode(&gated(0.5));
    assert!(!out.success, "|y| ≈ 1.0 > 0.5: the exit does not pay");
    assert_eq!((out.owned_steps, out.steps), (10, 20), "it still ends the episode at the exit");
    let last = got.last().unwrap();
    assert!(last.done && last.rewards == vec![0.0, 0.0], "the terminal window is done and unpaid: {last:?}");
    let (out, got, _) = reference_episode(&gated(2.0));
    assert!(out.success);
    assert_eq!(got.last().unwrap().rewards, vec![0.0, 1.0]);
    // A state the gate cannot read never pays.
    assert!(!ExitGate { tolerance: 1.0, offset: |_| None }.holds(Some(&[0.0])));
    assert!(!ExitGate { tolerance: 1.0, offset }.holds(None));
}

/// Like [`Slow`] until the item is past the pickup exit (x ≥ 1), then it pulls back: it cannot carry.
struct Drops;

impl Generalist for Drops {
    fn spec(&self) -> GeneralistSpec {
        Slow.spec()
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        Slow.encode(obs, out)
    }
    fn propose(&mut self, obs: &Observation, _: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        *out = ActionChunk::repeat(&[if obs.proprio[0] >= 1.0 { -0.5 } else { 0.5 }], 4);
        Ok(())
    }
}

#[test]
fn a_carried_exit_pays_only_when_the_generalist_carries_the_item_through_the_next_phase() {
    let carried = PhaseTask { carry: true, ..setup().4 };
    // Slow carries: after the pickup exit at step 20 the generalist takes x from 1.0 to the task's 1.5 in 10–11
    // steps of 0.05 (f32 sums).
    let (out, got, _) = reference_episode(&carried);
    assert!(out.success);
    assert_eq!(out.owned_steps, 10);
    assert!((30..=31).contains(&out.steps), "the carry's steps count, none of them owned: {}", out.steps);
    assert_eq!(got.len(), 5, "the carry adds no transition");
    let last = got.last().unwrap();
    assert!(last.done && last.rewards == vec![0.0, 1.0], "{last:?}");
    // Drops pulls the item back into pickup right after the exit: the exit does not pay, and π_k's last window
    // is terminal and unpaid.
    let (out, got, _) = reference_episode_under(&carried, &mut Drops);
    assert!(!out.success);
    assert_eq!((out.owned_steps, out.steps), (10, 21), "one generalist step back into pickup ends the carry");
    let last = got.last().unwrap();
    assert!(last.done && last.rewards == vec![0.0, 0.0], "{last:?}");
    // Without the carry the same exit pays at once.
    let (out, _, _) = reference_episode(&setup().4);
    assert!(out.success && out.steps == 20);
}

#[test]
fn an_owned_step_limit_truncates_the_episode_and_its_last_window_bootstraps() {
    let limited = PhaseTask { owned_step_limit: Some(5), ..setup().4 };
    let (out, got, _) = reference_episode(&limited);
    // The same reference that exits pickup after 10 owned steps (the warm-up test) stops at 5: 10 VLA steps, then 5.
    assert!(!out.success);
    assert_eq!((out.owned_steps, out.steps), (5, 15));
    // Anchors at owned steps 1, 3, 5; the window of the last is closed at the truncation with L = 1 and no reward,
    // and none is done: a truncation is not a terminal state, so every target still bootstraps.
    assert_eq!(got.iter().map(Transition::len).collect::<Vec<_>>(), vec![2, 2, 1]);
    assert!(got.iter().all(|t| !t.done && t.rewards.iter().all(|&r| r == 0.0)));
}

#[test]
fn online_episodes_update_between_steps_and_are_deterministic() {
    let run = || {
        let (mut env, mut rt, mut sel, mut learner, task) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut offline = ReplayBuffer::new(3, 2, 1, 100);
        let mut online = ReplayBuffer::new(3, 2, 1, 100);
        let mut sink = Vec::new();
        let mut credit = 0.0;
        run_phase_episode(
            EpisodeParts {
                env: &mut env,
                rt: &mut rt,
                generalist: &mut Slow,
                selector: &mut sel,
                learner: &mut learner,
                rng: &mut rng,
                offline: &offline.clone(),
                online: &mut online,
                credit: &mut credit,
            },
            &task,
            Mode::Reference,
            1,
            1,
            NO_UPDATES,
            Store::Offline,
            &mut sink,
        )
        .unwrap();
        for t in sink.drain(..) {
            offline.push(t).unwrap();
        }
        let plan = UpdatePlan { utd: 2.0, offline_fraction: 0.5, min_buffer: 1, online_mix_min: 0 };
        let mut outs = Vec::new();
        for ep in 0..3 {
            outs.push(
                run_phase_episode(
                    EpisodeParts {
                        env: &mut env,
                        rt: &mut rt,
                        generalist: &mut Slow,
                        selector: &mut sel,
                        learner: &mut learner,
                        rng: &mut rng,
                        offline: &offline,
                        online: &mut online,
                        credit: &mut credit,
                    },
                    &task,
                    Mode::Explore,
                    1,
                    10 + ep,
                    plan,
                    Store::Online,
                    &mut sink,
                )
                .unwrap(),
            );
        }
        let mean = learner.act_mean(&[0.7, 1.0, 0.7], &[0.5, 0.5]);
        (outs, online.items().to_vec(), mean)
    };
    let (a, buf_a, mean_a) = run();
    // UTD 2 per stored transition, exactly (the offline buffer already holds data, so updates start at once).
    assert!(a.iter().all(|o| o.owned_steps > 0 && o.transitions > 0));
    assert!(a.iter().all(|o| o.updates == 2 * o.transitions as u64), "{a:?}");
    assert!(
        buf_a.iter().all(|t| t.source == Source::Online && t.controllers.iter().all(|c| *c == ControllerId(1)))
    );
    let (b, buf_b, mean_b) = run();
    assert_eq!(a, b);
    assert_eq!(buf_a, buf_b);
    assert_eq!(mean_a, mean_b);
}

fn trainer(episodes: u32, eval_episodes: u32) -> TrainerConfig {
    TrainerConfig {
        episodes,
        warmup_episodes: 1,
        offline_updates: 4,
        budget: Budget::Utd { ratio: 1.5 },
        offline_fraction: 0.5,
        min_buffer: 1,
        online_mix_min: 0,
        owned_step_limit: None,
        anchor_stride: 1,
        checkpoint_every: 5,
        eval_every: 10,
        eval_episodes,
        buffer_capacity: 1000,
        items: vec![],
        entry_fraction: None,
        seed: 3,
    }
}

fn train_tiny(
    cfg: &TrainerConfig,
    dir: &std::path::Path,
    resume: bool,
    force: bool,
) -> Result<training::TrainSummary, training::TrainError> {
    train_observed(cfg, dir, resume, force, |t| t, &mut training::Quiet).0
}

/// [`train_tiny`] with `edit` applied to the setup's task and `observer` watching; also returns the env.
fn train_observed(
    cfg: &TrainerConfig,
    dir: &std::path::Path,
    resume: bool,
    force: bool,
    edit: impl FnOnce(PhaseTask) -> PhaseTask,
    observer: &mut dyn training::Observer,
) -> (Result<training::TrainSummary, training::TrainError>, Line) {
    let (mut env, mut rt, mut sel, learner, task) = setup();
    let dirs = TrainDirs { out: dir.join("specialist-pickup"), train: dir.join("specialist-pickup.train") };
    let out = training::train(
        cfg,
        learner.config().clone(),
        &edit(task),
        Scene {
            env: &mut env,
            rt: &mut rt,
            generalist: &mut Slow,
            selector: &mut sel,
            device: &routerlt_learn::default_device(),
        },
        vec![],
        &dirs,
        resume,
        force,
        observer,
    );
    (out, env)
}

#[test]
fn the_entry_share_reaches_every_warm_up_online_and_validation_reset() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainerConfig { entry_fraction: Some(0.5), ..trainer(5, 4) };
    let from_pickup = |mut t: PhaseTask| {
        t.reset.entry_state = Some("pickup".into());
        t
    };
    let (out, env) = train_observed(&cfg, dir.path(), false, false, from_pickup, &mut training::Quiet);
    out.unwrap();
    let base = training::VALIDATION_SEED_BASE;
    let (validation, practice): (Vec<_>, Vec<_>) = env.resets.iter().partition(|(seed, _)| *seed >= base);
    // Warm-up and online episodes are one sequence (1 warm-up, then 5 online), a full reset first.
    let got: Vec<bool> = practice.iter().map(|(_, e)| e.is_some()).collect();
    assert_eq!(got, [false, true, false, true, false, true], "{practice:?}");
    // Every validation point runs the same 4 episodes: full, entry, full, entry.
    assert!(!validation.is_empty());
    for (seed, entry) in &validation {
        assert_eq!(entry.is_some(), (seed - base) % 2 == 1, "validation seed {seed}: {entry:?}");
    }
}

#[test]
fn realized_utd_equals_the_configured_ratio_and_the_curve_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = trainer(4, 0);
    let s = train_tiny(&cfg, dir.path(), false, false).unwrap();
    // 1.5 updates per stored transition, carried as credit across transitions and episodes: exact up to the
    // fraction still owed at the end.
    let transitions = (s.online_updates as f64 / s.realized_utd).round();
    assert!(s.online_updates > 0);
    assert!((s.online_updates as f64 - 1.5 * transitions).abs() < 1.0, "{s:?}");
    assert_eq!(s.updates, s.online_updates + 4);
    let utd = training::read_curve_column(&dir.path().join("specialist-pickup.train"), "realized_utd").unwrap();
    assert_eq!(utd.len(), 4);
    assert!(utd.iter().all(|u| u.is_some_and(|u| (u - 1.5).abs() <= 0.5)), "{utd:?}");
    // The deviation and critic diagnostics are recorded.
    let dev = training::read_curve_column(&dir.path().join("specialist-pickup.train"), "actor_deviation").unwrap();
    assert!(dev.iter().all(|d| d.is_some_and(f64::is_finite)), "{dev:?}");
    // No validation: the final actor is deployed and selection.json says none was chosen.
    let sel: training::Selection = serde_json::from_slice(
        &std::fs::read(dir.path().join("specialist-pickup").join("selection.json")).unwrap(),
    )
    .unwrap();
    assert!(sel.chosen.is_none() && sel.points.is_empty());
}

#[test]
fn the_trainer_truncates_warmup_and_online_episodes_at_the_owned_step_limit() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = trainer(3, 0);
    cfg.owned_step_limit = Some(3);
    let s = train_tiny(&cfg, dir.path(), false, false).unwrap();
    let owned = training::read_curve_column(&dir.path().join("specialist-pickup.train"), "owned_steps").unwrap();
    // Pickup needs ≥ 5 owned steps at the largest action, so no limited episode exits its phase.
    assert_eq!(owned, vec![Some(3.0); 3]);
    assert_eq!(s.successes, 0);
    let mut bad = cfg.clone();
    bad.owned_step_limit = Some(0);
    let e = train_tiny(&bad, dir.path(), false, true).unwrap_err().to_string();
    assert!(e.contains("owned_step_limit"), "{e}");
}

#[test]
fn an_update_total_is_spread_over_the_episodes_and_reached() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = trainer(5, 0);
    cfg.budget = Budget::Updates { total: 40 };
    let s = train_tiny(&cfg, dir.path(), false, false).unwrap();
    // Every episode of this task stores the same number of transitions, so the plan lands on the total.
    assert!((38..=40).contains(&s.online_updates), "{s:?}");
}

#[test]
fn validation_points_choose_the_best_actor_ties_to_the_later_and_a_fresh_run_refuses_old_state() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = trainer(6, 2);
    let s = train_tiny(&cfg, dir.path(), false, false).unwrap();
    let sel: training::Selection = serde_json::from_slice(
        &std::fs::read(dir.path().join("specialist-pickup").join("selection.json")).unwrap(),
    )
    .unwrap();
    // After the offline fit, every 10 online updates, and at the end.
    assert!(sel.points.len() >= 3, "{sel:?}");
    assert_eq!(sel.points[0].online_episodes, 0);
    assert_eq!(sel.points.last().unwrap().online_episodes, 6);
    let best = sel.points.iter().map(|p| p.successes).max().unwrap();
    let chosen = sel.chosen.clone().unwrap();
    assert_eq!(chosen.successes, best);
    assert_eq!(&chosen, sel.points.iter().rev().find(|p| p.successes == best).unwrap(), "ties go to the later");
    assert_eq!(s.chosen, Some(chosen));
    // A fresh run over the state refuses without force, and a resume with other arguments names the field.
    let e = train_tiny(&cfg, dir.path(), false, false).unwrap_err();
    assert!(matches!(e, training::TrainError::Exists(_)), "{e}");
    let mut other = cfg.clone();
    other.offline_fraction = 0.25;
    let e = train_tiny(&other, dir.path(), true, false).unwrap_err().to_string();
    assert!(e.contains("offline_fraction"), "{e}");
    // A field only the new arguments set (an option left out of the saved config when unset) is named too.
    let added = TrainerConfig { entry_fraction: Some(0.5), ..cfg.clone() };
    let e = train_tiny(&added, dir.path(), true, false).unwrap_err().to_string();
    assert!(e.contains("field `entry_fraction` differs"), "{e}");
    train_tiny(&cfg, dir.path(), false, true).unwrap();
}

/// Copies the run's folders when online episode `at` ends: what a `kill -9` at that moment leaves on disk.
struct Snapshot {
    at: u64,
    from: std::path::PathBuf,
    to: std::path::PathBuf,
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

impl training::Observer for Snapshot {
    fn episode(&mut self, phase: &str, done: u64, _: u64, _: &str) {
        if phase == "online" && done == self.at {
            copy_dir(&self.from, &self.to);
        }
    }
}

#[test]
fn a_run_killed_mid_way_resumes_to_the_same_actor_bit_for_bit() {
    let full = tempfile::tempdir().unwrap();
    let cfg = trainer(8, 1);
    let a = train_tiny(&cfg, full.path(), false, false).unwrap();

    let live = tempfile::tempdir().unwrap();
    let killed = tempfile::tempdir().unwrap();
    {
        // Warm-up is 1 episode, so done = 6 is online episode 5 of 8: the last checkpoint is mid-run.
        let mut snap = Snapshot { at: 6, from: live.path().to_path_buf(), to: killed.path().to_path_buf() };
        train_observed(&cfg, live.path(), false, false, |t| t, &mut snap).0.unwrap();
    }
    let state = killed.path().join("specialist-pickup.train").join("state");
    let progress: serde_json::Value =
        serde_json::from_slice(&std::fs::read(state.join("progress.json")).unwrap()).unwrap();
    let done = progress["online_done"].as_u64().unwrap();
    assert!((1..8).contains(&done), "the snapshot holds a mid-run checkpoint, not {done}");
    // The same kill one instant later, inside the next checkpoint's swap: the last state has been moved aside
    // (`state.old-*`) and the new one is still a temporary. The resume must find the moved-aside state.
    let in_swap = tempfile::tempdir().unwrap();
    copy_dir(killed.path(), in_swap.path());
    let train_dir = in_swap.path().join("specialist-pickup.train");
    std::fs::rename(train_dir.join("state"), train_dir.join("state.old-4242-3")).unwrap();
    std::fs::create_dir(train_dir.join("state.tmp-4242-4")).unwrap();
    std::fs::write(train_dir.join("state.tmp-4242-4").join("progress.json"), b"{ half written").unwrap();

    let b = train_tiny(&cfg, killed.path(), true, false).unwrap();
    assert_eq!((a.updates, a.successes, &a.chosen), (b.updates, b.successes, &b.chosen));
    let read = |d: &std::path::Path| std::fs::read(d.join("specialist-pickup").join("model.safetensors")).unwrap();
    assert_eq!(read(full.path()), read(killed.path()), "the deployed actor must be the same bytes");

    let c = train_tiny(&cfg, in_swap.path(), true, false).unwrap();
    assert_eq!((a.updates, a.successes, &a.chosen), (c.updates, c.successes, &c.chosen));
    assert_eq!(read(full.path()), read(in_swap.path()), "resumed from the moved-aside state");
    let left: Vec<String> = std::fs::read_dir(&train_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(left.iter().all(|n| !n.starts_with("state.")), "temporaries and old states are cleared: {left:?}");
}
