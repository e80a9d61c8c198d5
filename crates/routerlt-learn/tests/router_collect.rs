//! Routing-label collection with scripted stand-ins for the env, the generalist and the specialist: the rows are
//! the privileged-routed rollout step for step, and a router trained on them routes the phase it was shown.
//! Relabel rounds: rollouts of a deployed selector are labelled with the privileged phase of the states they
//! reach, on fresh seeds, and the refit on the union is deterministic.

use routerlt_core::{
    ActionChunk, ControllerError, ControllerId, Encoding, Env, EnvError, EnvSpec, Generalist, GeneralistSpec,
    Observation, ResetOptions, RuleSelector, Runtime, RuntimeConfig, Specialist, StabilizerParams, Step, StepInfo,
};
use routerlt_learn::router::{
    CollectOptions, FitConfig, GridConstraints, LabelledEpisode, RELABEL_SEED_BASE, RELABEL_SEED_SPAN,
    RelabelOptions, RouterTrainOptions, RowSource, Split, StabilizerGrid, WindowSpec, collect_routing,
    label_rollouts, pooled_routing_episode, relabel, train_router,
};

/// A cart on a line: approach (x < 3), pickup (3 ≤ x < 6, critical), transport (x ≥ 6); ends at x ≥ 9.
struct Line {
    spec: EnvSpec,
    x: f32,
    t: u64,
    jitter: f32,
    /// The task option of every reset, in order.
    resets: Vec<Option<String>>,
    /// The seed of every reset, in order.
    seeds: Vec<u64>,
}

impl Line {
    fn new() -> Self {
        Self {
            spec: EnvSpec {
                name: "line".into(),
                action_dim: 1,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                proprio_dim: 1,
                cameras: vec![],
                phase_names: vec!["approach".into(), "pickup".into(), "transport".into()],
                critical_phases: vec!["pickup".into()],
                control_hz: 20.0,
                max_steps: 80,
            },
            x: 0.0,
            t: 0,
            jitter: 0.0,
            resets: Vec::new(),
            seeds: Vec::new(),
        }
    }

    fn phase(&self) -> u32 {
        if self.x < 3.0 {
            0
        } else if self.x < 6.0 {
            1
        } else {
            2
        }
    }

    fn obs(&self) -> (Observation, StepInfo) {
        let obs = Observation { t: self.t, proprio: vec![self.x], ..Default::default() };
        (obs, StepInfo { privileged_phase: Some(self.phase()), ..Default::default() })
    }
}

impl Env for Line {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        self.resets.push(options.task.clone());
        self.seeds.push(seed);
        self.x = 0.0;
        self.t = 0;
        // Per-seed speed so episodes differ in length.
        self.jitter = (seed % 5) as f32 * 0.02;
        Ok(self.obs())
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        routerlt_core::check_action(&self.spec, action)?;
        self.x += action[0].clamp(-1.0, 1.0) + self.jitter;
        self.t += 1;
        let (observation, info) = self.obs();
        let terminated = self.x >= 9.0;
        let truncated = self.t >= u64::from(self.spec.max_steps);
        Ok(Step { observation, reward: f32::from(u8::from(terminated)), terminated, truncated, info })
    }
}

/// z_t = [x, x − 3, x − 6] — the phase is a threshold of the latent, so a selector can learn it.
struct Scripted {
    encodes: u64,
}

impl Generalist for Scripted {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: 8, action_dim: 1, latent_dim: 3 }
    }

    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        self.encodes += 1;
        let x = obs.proprio[0];
        out.z = vec![x, x - 3.0, x - 6.0];
        out.t = obs.t;
        Ok(())
    }

    fn propose(&mut self, _obs: &Observation, _e: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        *out = ActionChunk::repeat(&[0.3], 8);
        Ok(())
    }
}

/// A slower, careful "specialist".
struct Careful;

impl Specialist for Careful {
    fn chunk_len(&self) -> usize {
        4
    }

    fn act(
        &mut self,
        _z: &[f32],
        _q: &[f32],
        _r: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        *out = ActionChunk::repeat(&[0.15], 4);
        Ok(())
    }
}

fn runtime() -> RuntimeConfig {
    RuntimeConfig {
        delta_r: 2,
        c_vla: 4,
        c_spec: 4,
        window: 2,
        stride: 4,
        latent_dim: 3,
        eta: StabilizerParams::default(),
        num_specialists: 1,
        action_low: vec![-1.0],
        action_high: vec![1.0],
        hold_action: None,
    }
}

fn collect(episodes: usize) -> (routerlt_learn::router::RoutingMeta, Vec<routerlt_learn::router::RoutingRow>) {
    let mut env = Line::new();
    let mut g = Scripted { encodes: 0 };
    let mut careful = Careful;
    let mut specs: Vec<&mut dyn Specialist> = vec![&mut careful];
    let opts = CollectOptions {
        episodes,
        val_fraction: 0.25,
        seed: 10,
        reset: ResetOptions::default(),
        tasks: Vec::new(),
        entry: None,
    };
    let mut seen = Vec::new();
    let out =
        collect_routing(&mut env, &runtime(), &mut g, &mut specs, &opts, &mut |i, n, _| seen.push((i, n))).unwrap();
    assert_eq!(seen.len(), episodes);
    out
}

#[test]
fn routing_episodes_take_the_task_variants_in_turn() {
    let mut env = Line::new();
    let mut g = Scripted { encodes: 0 };
    let mut careful = Careful;
    let mut specs: Vec<&mut dyn Specialist> = vec![&mut careful];
    let tasks = vec!["butter".to_string(), "milk".to_string()];
    let opts = CollectOptions {
        episodes: 3,
        val_fraction: 0.25,
        seed: 10,
        reset: ResetOptions::default(),
        tasks,
        entry: None,
    };
    collect_routing(&mut env, &runtime(), &mut g, &mut specs, &opts, &mut |_, _, _| {}).unwrap();
    let want: Vec<Option<String>> = ["butter", "milk", "butter"].iter().map(|t| Some(t.to_string())).collect();
    assert_eq!(env.resets, want);
}

#[test]
fn rows_follow_the_privileged_rollout_and_the_specialist_slows_the_critical_phase() {
    let (meta, rows) = collect(8);
    assert_eq!((meta.train_episodes, meta.val_episodes, meta.d_z, meta.controllers, meta.delta_r), (6, 2, 3, 2, 2));
    assert!(rows.iter().filter(|r| r.split == Split::Val).all(|r| r.episode >= 6));
    for r in &rows {
        assert_eq!(r.label, u8::from(r.privileged_phase == Some(1)), "ȳ = g(y) at episode {} t {}", r.episode, r.t);
        if r.t % 2 == 0 {
            assert_eq!(r.z.len(), 3, "z must be recorded at every decision (episode {} t {})", r.episode, r.t);
            // z_t is the encoding of o_t (x - 3 is its second component).
            assert!((r.z[1] - (r.z[0] - 3.0)).abs() < 1e-6);
        }
    }
    // Under privileged routing the 0.15-per-step specialist drives the 3-unit pickup phase: ≥ 15 steps there.
    let ep0: Vec<_> = rows.iter().filter(|r| r.episode == 0).collect();
    let pickup = ep0.iter().filter(|r| r.label == 1).count();
    assert!(pickup >= 15, "pickup lasted {pickup} steps: the specialist did not hold control");
    assert_eq!(collect(8).1, rows, "collection is deterministic");
}

#[test]
fn router_trained_on_collected_rows_recovers_the_phase() {
    let (meta, rows) = collect(16);
    let opts = RouterTrainOptions {
        fit: FitConfig { epochs: 80, batch_size: 64, lr: 1e-2, patience: 20, seed: 1, ..FitConfig::default() },
        critical_phases: meta.critical_phases.clone(),
        ..train_options(meta.delta_r)
    };
    let trained =
        train_router(&rows, meta.d_z, meta.controllers, &opts, &routerlt_learn::default_device(), &mut |_| {})
            .unwrap();
    assert!(trained.fit.best_val_auprc > 0.95, "AUPRC {}", trained.fit.best_val_auprc);
    assert!(trained.grid.feasible && trained.grid.chosen.entry_recall == 1.0, "{:?}", trained.grid.chosen);
    let lines = String::from_utf8(trained.val_predictions_jsonl()).unwrap();
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    assert!(first.get("label").is_some() && first.get("score").is_some(), "{first}");
    assert_eq!(lines.lines().count(), trained.fit.val_windows);
}

/// Stage-4 options of these tests: W = 2, Δ = 4 steps, a small grid.
fn train_options(delta_r: usize) -> RouterTrainOptions {
    RouterTrainOptions {
        window: WindowSpec { w: 2, stride: 4, delta_r },
        fit: FitConfig { epochs: 30, batch_size: 64, lr: 1e-2, patience: 10, seed: 3, ..FitConfig::default() },
        grid: StabilizerGrid {
            tau_enter: vec![0.5, 0.7],
            tau_exit: vec![0.3, 0.5],
            d_enter: vec![1, 2],
            d_exit: vec![1],
            d_occ: vec![0],
        },
        constraints: GridConstraints { tolerance: 2, ..Default::default() },
        critical_phases: vec!["pickup".into()],
    }
}

#[test]
fn relabelled_rows_carry_the_privileged_phase_of_the_state_the_deployed_selector_reached() {
    // A deployed selector whose false entry is known: it never enters during pickup (3 ≤ x < 6) and enters the
    // specialist during transport (6.5 ≤ x < 8), where the privileged phase is transport and ȳ = VLA.
    let mut selector = RuleSelector::new(2, |input: &routerlt_core::SelectorInput<'_>| {
        let x = input.window[input.window.len() - 3];
        if (6.5..8.0).contains(&x) { ControllerId::specialist(0) } else { ControllerId::GENERALIST }
    });
    let mut cfg = runtime();
    cfg.eta = StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 };
    let mut rt = Runtime::new(cfg).unwrap();
    let (mut env, mut g, mut careful) = (Line::new(), Scripted { encodes: 0 }, Careful);
    let mut specs: Vec<&mut dyn Specialist> = vec![&mut careful];
    let plan: Vec<LabelledEpisode> = (0..2)
        .map(|i| LabelledEpisode {
            episode: 100 + i,
            seed: RELABEL_SEED_BASE + i,
            reset: ResetOptions::default(),
            split: if i == 0 { Split::Train } else { Split::Val },
        })
        .collect();
    let (mut rows, mut outcomes) = (Vec::new(), Vec::new());
    label_rollouts(
        &mut env,
        &mut rt,
        &mut g,
        &mut specs,
        &mut selector,
        &plan,
        RowSource::Relabel(1),
        &mut rows,
        &mut |_, o| outcomes.push(o.clone()),
    )
    .unwrap();
    assert_eq!(env.seeds, vec![RELABEL_SEED_BASE, RELABEL_SEED_BASE + 1]);
    let mut offset = 0;
    for (ep, o) in plan.iter().zip(&outcomes) {
        let ep_rows = &rows[offset..offset + o.steps as usize];
        offset += o.steps as usize;
        assert!(ep_rows.iter().all(|r| r.episode == ep.episode && r.split == ep.split));
        assert!(ep_rows.iter().all(|r| r.source == RowSource::Relabel(1)));
        let owned: Vec<_> = ep_rows.iter().zip(&o.controllers).filter(|(_, c)| c.index() == 1).collect();
        assert!(!owned.is_empty(), "episode {}: the scripted false entry never happened", ep.episode);
        for (r, _) in owned {
            // The state reached under the specialist is transport: labelled VLA, never the specialist.
            assert_eq!((r.privileged_phase, r.label), (Some(2), 0), "episode {} t {}", r.episode, r.t);
        }
        for r in ep_rows.iter().filter(|r| !r.z.is_empty()) {
            // ȳ_t is g(y_t) of the observed state: pickup exactly where 3 ≤ x < 6.
            assert_eq!(r.label, u8::from((3.0..6.0).contains(&r.z[0])), "episode {} t {}", r.episode, r.t);
        }
        let strict = pooled_routing_episode(&o.controllers, &o.labels, 2, 0);
        assert_eq!((strict.entries, strict.false_entries, strict.covered), (1, 1, 0), "{strict:?}");
        assert_eq!(strict.target_intervals, 1);
    }
    assert_eq!(offset, rows.len());
}

fn relabel_once(
    rounds: u32,
) -> (routerlt_learn::router::Relabelled, Vec<u64>, routerlt_learn::router::RoutingMeta) {
    let (meta, rows) = collect(12);
    let mut env = Line::new();
    let mut g = Scripted { encodes: 0 };
    let mut careful = Careful;
    let mut specs: Vec<&mut dyn Specialist> = vec![&mut careful];
    let opts = RelabelOptions {
        rounds,
        episodes: 4,
        val_fraction: meta.val_fraction(),
        reset: ResetOptions::default(),
        tasks: meta.tasks.clone(),
    };
    let mut per_round = vec![0usize; rounds as usize + 1];
    let out = relabel(
        &mut env,
        &runtime(),
        &mut g,
        &mut specs,
        &meta,
        rows,
        &train_options(meta.delta_r),
        &opts,
        &routerlt_learn::default_device(),
        &mut |_, _| {},
        &mut |r, _, _| per_round[r as usize] += 1,
    )
    .unwrap();
    assert_eq!(per_round[1..], vec![4; rounds as usize][..]);
    (out, env.seeds, meta)
}

#[test]
fn relabel_rounds_run_on_fresh_seeds_and_never_on_held_out_or_privileged_ones() {
    let (out, seeds, privileged) = relabel_once(2);
    let held_out = 1_000_000_000_000u64;
    let first_set = privileged.seed..privileged.seed + 12;
    assert_eq!(out.meta.relabel.len(), 2);
    let recorded: Vec<u64> = out.meta.relabel.iter().flat_map(|r| r.seeds.clone()).collect();
    assert_eq!(seeds, recorded, "the env was reset with exactly the recorded seeds");
    let mut unique = recorded.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), 8, "a seed was reused across rounds: {recorded:?}");
    for s in &recorded {
        assert!(*s < held_out && (RELABEL_SEED_BASE..RELABEL_SEED_BASE + RELABEL_SEED_SPAN).contains(s), "{s}");
        assert!(!first_set.contains(s), "{s} is a privileged seed");
    }
    for (k, r) in out.meta.relabel.iter().enumerate() {
        assert_eq!(r.round, k as u32 + 1);
        assert_eq!((r.train_episodes, r.val_episodes), (3, 1), "split like the privileged set (a quarter)");
        assert_eq!(r.first_episode, 12 + 4 * k as u64);
        let rows: Vec<_> = out.rows.iter().filter(|x| x.source == RowSource::Relabel(r.round)).collect();
        assert!(rows.iter().all(|x| (r.first_episode..r.first_episode + 4).contains(&x.episode)));
        assert!(rows.iter().all(|x| (x.split == Split::Val) == (x.episode == r.first_episode + 3)));
        assert_eq!(rows.len() as u64, r.steps);
        assert_eq!(r.deployed.strict.episodes, 4);
    }
    assert!(out.rows.iter().filter(|x| x.episode < 12).all(|x| x.source == RowSource::Privileged));
    // Every round's fit is recorded, in the dataset's meta and in metrics.json.
    assert_eq!(out.meta.rounds.iter().map(|r| r.round).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(out.meta.rounds[0].val_episodes, 3);
    assert_eq!(out.meta.rounds[2].val_episodes, 5, "each round adds its validation rollout");
    assert_eq!(out.meta.rounds[2].privileged_val.eta, out.meta.rounds[2].eta);
    let m = out.router.metrics_json(3);
    assert_eq!(m["relabel_rounds"], 2);
    assert_eq!(m["rounds"].as_array().unwrap().len(), 3);
    assert_eq!(m["rounds"][2]["val_auprc"], m["val_auprc"]);
    assert_eq!(m["rounds"][2]["eta"], m["eta"]);
    assert!(m["rounds"][1]["privileged_val"]["false_entries_per_episode"].is_number());
    // The union round-trips through the dataset format.
    let d = tempfile::tempdir().unwrap();
    routerlt_learn::router::write_routing_dataset(&d.path().join("u"), &out.meta, &out.rows).unwrap();
    let (m2, r2) = routerlt_learn::router::read_routing_dataset(&d.path().join("u")).unwrap();
    assert!(r2 == out.rows, "the rows round-trip");
    // (serde_json's float parsing may differ from the written f64 in the last bit: compare what is exact.)
    assert_eq!(
        m2.relabel.iter().map(|r| (r.round, r.seeds.clone(), r.steps)).collect::<Vec<_>>(),
        out.meta.relabel.iter().map(|r| (r.round, r.seeds.clone(), r.steps)).collect::<Vec<_>>()
    );
    assert_eq!(
        m2.rounds.iter().map(|r| (r.round, r.eta, r.val_windows)).collect::<Vec<_>>(),
        out.meta.rounds.iter().map(|r| (r.round, r.eta, r.val_windows)).collect::<Vec<_>>()
    );
}

#[test]
fn refitting_on_the_union_is_deterministic() {
    let (a, sa, _) = relabel_once(1);
    let (b, sb, _) = relabel_once(1);
    assert_eq!(sa, sb);
    assert_eq!(a.rows, b.rows, "the relabel rollouts replay bitwise");
    assert_eq!(a.router.selector.weights(), b.router.selector.weights(), "same seed → identical weights");
    assert_eq!(a.router.metrics_json(10), b.router.metrics_json(10));
    assert_eq!(a.meta, b.meta);
}

#[test]
fn relabelling_refuses_a_privileged_set_whose_seeds_meet_the_relabel_range() {
    let (mut meta, rows) = collect(4);
    meta.seed = RELABEL_SEED_BASE - 2;
    let (mut env, mut g, mut careful) = (Line::new(), Scripted { encodes: 0 }, Careful);
    let mut specs: Vec<&mut dyn Specialist> = vec![&mut careful];
    let opts = RelabelOptions {
        rounds: 1,
        episodes: 4,
        val_fraction: 0.25,
        reset: ResetOptions::default(),
        tasks: Vec::new(),
    };
    let err = relabel(
        &mut env,
        &runtime(),
        &mut g,
        &mut specs,
        &meta,
        rows.clone(),
        &train_options(meta.delta_r),
        &opts,
        &routerlt_learn::default_device(),
        &mut |_, _| {},
        &mut |_, _, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("meta.json") && err.contains("seed") && err.contains("overlap"), "{err}");
    assert!(env.seeds.is_empty(), "nothing ran");
    for rounds in [0, 11] {
        let err = relabel(
            &mut env,
            &runtime(),
            &mut g,
            &mut specs,
            &collect(4).0,
            rows.clone(),
            &train_options(2),
            &RelabelOptions { rounds, ..opts.clone() },
            &routerlt_learn::default_device(),
            &mut |_, _| {},
            &mut |_, _, _| {},
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("relabel rounds"), "{err}");
    }
}
