//! Routing-label collection with scripted stand-ins for the env, the generalist and the specialist: the rows are
//! the privileged-routed rollout step for step, and a router trained on them routes the phase it was shown.

use routerlt_core::{
    ActionChunk, ControllerError, Encoding, Env, EnvError, EnvSpec, Generalist, GeneralistSpec, Observation,
    ResetOptions, RuntimeConfig, Specialist, StabilizerParams, Step, StepInfo,
};
use routerlt_learn::router::{
    CollectOptions, FitConfig, GridConstraints, RouterTrainOptions, Split, StabilizerGrid, WindowSpec,
    collect_routing, train_router,
};

/// A cart on a line: approach (x < 3), pickup (3 ≤ x < 6, critical), transport (x ≥ 6); ends at x ≥ 9.
struct Line {
    spec: EnvSpec,
    x: f32,
    t: u64,
    jitter: f32,
    /// The task option of every reset, in order.
    resets: Vec<Option<String>>,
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
        window: WindowSpec { w: 2, stride: 4, delta_r: meta.delta_r },
        fit: FitConfig { epochs: 80, batch_size: 64, lr: 1e-2, patience: 20, seed: 1, ..FitConfig::default() },
        grid: StabilizerGrid {
            tau_enter: vec![0.5, 0.7],
            tau_exit: vec![0.3, 0.5],
            d_enter: vec![1, 2],
            d_exit: vec![1],
            d_occ: vec![0],
        },
        constraints: GridConstraints { tolerance: 2, ..Default::default() },
        critical_phases: meta.critical_phases.clone(),
    };
    let trained = train_router(&rows, meta.d_z, meta.controllers, &opts, &mut |_| {}).unwrap();
    assert!(trained.fit.best_val_auprc > 0.95, "AUPRC {}", trained.fit.best_val_auprc);
    assert!(trained.grid.feasible && trained.grid.chosen.entry_recall == 1.0, "{:?}", trained.grid.chosen);
    let lines = String::from_utf8(trained.val_predictions_jsonl()).unwrap();
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    assert!(first.get("label").is_some() && first.get("score").is_some(), "{first}");
    assert_eq!(lines.lines().count(), trained.fit.val_windows);
}
