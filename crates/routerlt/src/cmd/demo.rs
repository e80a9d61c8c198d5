//! `routerlt demo`: the README's main command. It deploys the pick-place stack the repository ships — the
//! generalist, the RL-token encoder and the pickup specialist that `routerlt reproduce --task pick-place --profile
//! default --only-seed 0` trained (`assets/demo-stack/`, 1.6 MB, with their stage configurations and SHA-256s in
//! `MANIFEST.json`) — retrains what fits in a few minutes (routing labels under privileged routing, the phase
//! selector f_φ and the stabilizer's η), and evaluates VLA@10, oracle-routed RLT and RouteRLT on the 60 held-out
//! episodes plus the isolated pickup, printing each rate with its Wilson 95 % interval. Training the stack itself
//! takes ≈ 45 min on 2 cores, so the demo evaluates it rather than retraining it; `--quick-train` instead runs
//! the small `demo` profile end to end (its specialists are too short-trained to help), and `--toy` runs
//! Algorithm 1 with scripted controllers on a toy reach and prints the ownership timeline.

use anyhow::Context;
use routerlt::pipeline::components::Protocol;
use routerlt::pipeline::method::Method;
use routerlt::pipeline::stages::StageRunner;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use routerlt_core::{
    ActionChunk, ControllerError, ControllerId, Controllers, Encoding, Env, EnvError, EnvSpec, EpisodeTrace,
    Generalist, GeneralistSpec, Observation, PrivilegedSelector, ResetOptions, Runtime, RuntimeConfig, Specialist,
    StabilizerParams, Step, StepInfo, TraceRecord, run_episode,
};

/// Arguments of `routerlt demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Episode seed (toy).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run the scripted toy episode instead of the pipeline.
    #[arg(long)]
    pub toy: bool,
    /// Run directory.
    #[arg(long, default_value = "runs/demo")]
    pub run: PathBuf,
    /// The stack to deploy (default: the one the repository ships, `crates/routerlt/assets/demo-stack`).
    #[arg(long)]
    pub stack: Option<PathBuf>,
    /// Held-out episodes per method.
    #[arg(long, default_value_t = 60)]
    pub episodes: usize,
    /// Routing-label episodes for the retrained phase selector (the default profile's 60).
    #[arg(long, default_value_t = 60)]
    pub routing_episodes: usize,
    /// Train the small `demo` profile end to end instead of deploying the shipped stack.
    #[arg(long)]
    pub quick_train: bool,
    /// Write a stack from a reproduction's seed folder (e.g. `runs/pick-place-default/seed0`) into `--stack` (or the
    /// shipped location) with its manifest, then exit.
    #[arg(long)]
    pub pack: Option<PathBuf>,
}

/// The parts of a stack, each a model folder of a run directory.
const PARTS: [&str; 3] = ["vla", "encoder", "specialist-pickup"];
/// The files of a part that deployment reads (or that say how it was chosen).
const FILES: [&str; 5] = ["config.json", "model.safetensors", "tokenizer.json", "selection.json", "metrics.json"];

/// The files every part must have.
const REQUIRED: [&str; 2] = ["config.json", "model.safetensors"];

/// `MANIFEST.json` of a shipped stack.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    /// How the stack was trained.
    command: String,
    /// Training seed (the seed folder's).
    seed: u64,
    /// Per part: its stage key and configuration (from the stage marker) and the SHA-256 of every file.
    parts: BTreeMap<String, Part>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Part {
    stage_key: String,
    config: serde_json::Value,
    sha256: BTreeMap<String, String>,
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn shipped_stack() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join("demo-stack")
}

/// `--pack`: copy the parts of a seed folder and write the manifest.
fn pack(from: &Path, to: &Path, seed: u64) -> anyhow::Result<()> {
    let mut parts = BTreeMap::new();
    for part in PARTS {
        let src = from.join(part);
        let marker: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(src.join(".stage.json"))
                .with_context(|| format!("{}: not a completed stage of a reproduction", src.display()))?,
        )?;
        let dst = to.join(part);
        std::fs::create_dir_all(&dst)?;
        let mut sha256 = BTreeMap::new();
        for f in FILES {
            let path = src.join(f);
            let bytes = match std::fs::read(&path) {
                Ok(b) => b,
                // Only the optional files may be absent; anything else (a read error) is an error.
                Err(e) if e.kind() == std::io::ErrorKind::NotFound && !REQUIRED.contains(&f) => continue,
                Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
            };
            sha256.insert(f.to_string(), sha256_hex(&bytes));
            routerlt_data::atomic::write_atomic(dst.join(f), &bytes)?;
        }
        let stage_key = marker["stage_key"].as_str().unwrap_or_default().to_string();
        parts.insert(part.to_string(), Part { stage_key, config: marker["config"].clone(), sha256 });
    }
    let m = Manifest {
        command: format!("routerlt reproduce --task pick-place --profile default --only-seed {seed}"),
        seed,
        parts,
    };
    routerlt_data::atomic::write_atomic(to.join("MANIFEST.json"), serde_json::to_string_pretty(&m)?.as_bytes())?;
    println!("packed {} into {}", from.display(), to.display());
    Ok(())
}

/// Deploy the stack in `args.run`, retrain routing, evaluate, print.
fn deploy(args: &Args) -> anyhow::Result<()> {
    let stack = args.stack.clone().unwrap_or_else(shipped_stack);
    let mpath = stack.join("MANIFEST.json");
    let manifest: Manifest = serde_json::from_str(
        &std::fs::read_to_string(&mpath)
            .with_context(|| format!("reading the stack's manifest {}", mpath.display()))?,
    )
    .with_context(|| format!("parsing {}", mpath.display()))?;
    if args.episodes == 0 || args.episodes > 10_000 {
        routerlt::usage_bail!("--episodes {}: must be in 1..=10000", args.episodes);
    }
    if args.routing_episodes < 2 || args.routing_episodes > 10_000 {
        routerlt::usage_bail!("--routing-episodes {}: must be in 2..=10000", args.routing_episodes);
    }
    println!(
        "routerlt demo — deploying the shipped pick-place stack ({}, training seed {}) into {}",
        manifest.command,
        manifest.seed,
        args.run.display()
    );
    let mut st = StageRunner::new(&args.run)?;
    for (name, part) in &manifest.parts {
        // Each part is a stage keyed by its files' hashes: a changed stack redeploys, an unchanged one is cached.
        st.run(name, &part.sha256, |dir| {
            for (f, want) in &part.sha256 {
                let src = stack.join(name).join(f);
                let bytes = std::fs::read(&src).with_context(|| format!("reading {}", src.display()))?;
                if sha256_hex(&bytes) != *want {
                    anyhow::bail!("{}: SHA-256 differs from {}", src.display(), mpath.display());
                }
                routerlt_data::atomic::write_atomic(dir.join(f), &bytes)?;
            }
            Ok(())
        })?;
    }
    let task = routerlt_sim::Task::PickPlace;
    let mut prof = routerlt::pipeline::profile::Profile::named("default").expect("the default profile exists");
    prof.eval_episodes = args.episodes;
    prof.routing_episodes = args.routing_episodes;
    // The demo deploys the shipped stack as the README describes it: no relabel rounds.
    prof.relabel_rounds = 0;
    let env = task.make_env(&routerlt_sim::SimConfig::default())?;
    let proto = Protocol::for_task(task, env.spec().control_hz);
    drop(env);
    let seed = manifest.seed;
    println!("== routing labels under privileged routing, f_φ and η (stage 4) ...");
    routerlt::pipeline::reproduce::routing_and_router(&mut st, &args.run, "", task, &prof, &proto, seed)?;
    println!("== evaluation on {} held-out episodes ...", args.episodes);
    let report_path = args.run.join("report.json");
    let methods = [Method::Vla(10), Method::OracleRlt, Method::RouterLt];
    routerlt::pipeline::reproduce::evaluate_methods(
        &mut st,
        &args.run,
        task,
        &methods,
        &prof,
        seed,
        None,
        &proto,
        &report_path,
    )?;
    routerlt::pipeline::reproduce::isolated_from_handovers(
        &mut st,
        &args.run,
        task,
        &prof,
        seed,
        "pickup",
        None,
        &report_path,
    )?;
    let report = routerlt::pipeline::eval::read_report(&report_path)?.context("the evaluation wrote no report")?;
    print_table(&report);
    println!("report: {} (traces in {})", report_path.display(), args.run.join("traces").display());
    Ok(())
}

/// A rate with its Wilson 95 % interval, in percent.
fn with_ci(r: &routerlt::pipeline::report::MethodReport, key: &str) -> String {
    let rate = 100.0 * r.rates.get(key).copied().unwrap_or(0.0);
    match r.wilson95.get(key) {
        Some([lo, hi]) => format!("{rate:5.1} [{:4.1}, {:5.1}]", 100.0 * lo, 100.0 * hi),
        None => format!("{rate:5.1}"),
    }
}

fn print_table(report: &routerlt::pipeline::report::Report) {
    println!(
        "\n{:<26} {:>9} {:>22} {:>22} {:>8} {:>12}",
        "method", "episodes", "full task % [95 % CI]", "pickup % [95 % CI]", "recall", "false entr."
    );
    for r in report.methods.iter().chain(&report.isolated) {
        let routing = r.routing.first();
        let recall = routing
            .and_then(|x| x.near_boundary.entry_recall)
            .filter(|_| r.method == "routerlt")
            .map_or("–".into(), |v| format!("{v:.3}"));
        let fe = routing.filter(|_| r.method == "routerlt").map_or("–".into(), |x| {
            format!("{} in {} ep.", x.strict.false_entries, x.strict.episodes_with_false_entry)
        });
        let full = if r.method.contains("-entry-") { "(isolated)".to_string() } else { with_ci(r, "success") };
        println!(
            "{:<26} {:>9} {:>22} {:>22} {:>8} {:>12}",
            r.method,
            r.episodes,
            full,
            with_ci(r, "pickup"),
            recall,
            fe
        );
    }
    for sk in &report.skipped {
        println!("{:<26} not evaluated: {}", sk.method, sk.reason);
    }
    let checked: u64 = report.methods.iter().chain(&report.isolated).map(|m| m.provenance.episodes_checked).sum();
    let bad: u64 = report.methods.iter().chain(&report.isolated).map(|m| m.provenance.violations).sum();
    println!(
        "provenance audit: {checked} episodes checked, {bad} violations. Intervals are Wilson 95 %: with 60 episodes \
         a difference under ≈ 15 pp is within the noise of one seed."
    );
}

/// A 1-D reach: bring x to rest within 5 mm of the goal; the last 5 cm are the precision-critical phase.
struct ToyReach {
    spec: EnvSpec,
    x: f32,
    goal: f32,
    t: u32,
    last_speed: f32,
}

impl ToyReach {
    fn new() -> Self {
        Self {
            spec: EnvSpec {
                name: "toy-reach".into(),
                action_dim: 1,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                proprio_dim: 1,
                cameras: vec![],
                phase_names: vec!["approach".into(), "align".into(), "done".into()],
                critical_phases: vec!["align".into()],
                control_hz: 20.0,
                max_steps: 60,
            },
            x: 0.0,
            goal: 1.0,
            t: 0,
            last_speed: 1.0,
        }
    }

    fn info(&self) -> StepInfo {
        let d = (self.goal - self.x).abs();
        let done = d < 0.005 && self.last_speed < 0.1;
        let phase = if done {
            2
        } else if d < 0.05 {
            1
        } else {
            0
        };
        let mut info = StepInfo { privileged_phase: Some(phase), ..Default::default() };
        info.stages.success = phase == 2;
        info
    }

    fn obs(&self) -> Observation {
        Observation {
            t: self.t as u64,
            proprio: vec![self.x],
            instruction: "reach the goal".into(),
            images: vec![],
        }
    }
}

impl Env for ToyReach {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64, _o: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        self.x = 0.0;
        self.goal = 0.8 + (seed % 7) as f32 * 0.05;
        self.t = 0;
        self.last_speed = 1.0;
        Ok((self.obs(), self.info()))
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        routerlt_core::check_action(&self.spec, action)?;
        let a = action[0].clamp(-1.0, 1.0);
        self.x += 0.1 * a;
        self.last_speed = a.abs();
        self.t += 1;
        let info = self.info();
        let terminated = info.stages.success;
        Ok(Step {
            observation: self.obs(),
            reward: f32::from(u8::from(terminated)),
            terminated,
            truncated: self.t >= self.spec.max_steps,
            info,
        })
    }
}

/// A coarse generalist: aims 2 cm past the goal, so alone it never comes to rest inside the 5 mm tolerance.
struct CoarseGeneralist {
    goal_estimate: f32,
}

impl Generalist for CoarseGeneralist {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: 10, action_dim: 1, latent_dim: 1 }
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        out.z = vec![obs.proprio[0]];
        Ok(())
    }
    fn propose(&mut self, obs: &Observation, _e: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        let mut x = obs.proprio[0];
        let mut rows = Vec::with_capacity(10);
        for _ in 0..10 {
            let a = (10.0 * (self.goal_estimate + 0.02 - x)).clamp(-1.0, 1.0);
            x += 0.1 * a;
            rows.push(a);
        }
        *out = ActionChunk::new(1, rows).expect("d_a = 1");
        Ok(())
    }
}

/// A precise specialist: proportional control on the true goal.
struct FineSpecialist {
    goal: f32,
}

impl Specialist for FineSpecialist {
    fn chunk_len(&self) -> usize {
        5
    }
    fn act(
        &mut self,
        z: &[f32],
        _q: &[f32],
        _r: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        let mut x = z[0];
        let mut rows = Vec::with_capacity(5);
        for _ in 0..5 {
            let a = (5.0 * (self.goal - x)).clamp(-1.0, 1.0);
            x += 0.1 * a;
            rows.push(a);
        }
        *out = ActionChunk::new(1, rows).expect("d_a = 1");
        Ok(())
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.toy {
        return toy(args);
    }
    if let Some(from) = &args.pack {
        let to = args.stack.clone().unwrap_or_else(shipped_stack);
        let Some(seed) = from
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("seed"))
            .and_then(|n| n.parse().ok())
        else {
            routerlt::usage_bail!("--pack {}: expected a reproduction's seed folder (…/seed<S>)", from.display());
        };
        return pack(from, &to, seed);
    }
    if !args.quick_train {
        return deploy(&args);
    }
    println!("routerlt demo — quick pick-place reproduction (1 seed, demo budgets) into {}", args.run.display());
    let r = routerlt::pipeline::reproduce::ReproduceStage {
        task: routerlt_sim::Task::PickPlace,
        seeds: 1,
        profile: "demo".into(),
        run: Some(args.run.clone()),
        episodes: None,
        protocol: vec![],
        only_seed: None,
        grad_shards: None,
        no_ablations: false,
    };
    let out = routerlt::pipeline::reproduce::reproduce(&r)?;
    routerlt::pipeline::reproduce::print_summary(&out.report, &["vla@10", "oracle-rlt", "routerlt"]);
    println!("report: {}", out.run.join("report.md").display());
    Ok(())
}

/// The toy episode: Algorithm 1 with scripted controllers, printing the ownership timeline.
fn toy(args: Args) -> anyhow::Result<()> {
    println!("routerlt demo --toy — Algorithm 1 on a toy reach with scripted controllers (privileged routing).\n");
    let mut env = ToyReach::new();
    let (_, _) = env.reset(args.seed, &ResetOptions::default())?;
    let goal = env.goal;
    let cfg = RuntimeConfig {
        delta_r: 1,
        c_vla: 10,
        c_spec: 5,
        window: 2,
        stride: 1,
        latent_dim: 1,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: 1,
        action_low: vec![-1.0],
        action_high: vec![1.0],
        hold_action: None,
    };
    let mut rt = Runtime::new(cfg)?;
    let mut g = CoarseGeneralist { goal_estimate: goal };
    let mut s = FineSpecialist { goal };
    let mut sel = PrivilegedSelector::from_spec(env.spec());
    let mut specs: [&mut dyn Specialist; 1] = [&mut s];
    let mut ctl = Controllers { generalist: &mut g, specialists: &mut specs, selector: &mut sel };
    let mut trace = EpisodeTrace::default();
    let mut timeline = String::new();
    let summary = run_episode(&mut env, &mut rt, &mut ctl, args.seed, &ResetOptions::default(), &mut |ctx| {
        timeline.push(if ctx.output.controller == ControllerId::GENERALIST { 'V' } else { '1' });
        trace.push(TraceRecord::new(
            0,
            ctx.output,
            ctx.posterior,
            ctx.action,
            ctx.step.reward,
            ctx.step.terminated || ctx.step.truncated,
            ctx.info.privileged_phase.map(|p| ["approach", "align", "done"][p as usize].to_string()),
        ));
        true
    })?;
    let prov = trace.verify_provenance();
    println!("ownership (V = VLA, 1 = π1): {timeline}");
    println!(
        "steps {}  success {}  switches {}  provenance: {} steps checked, {} violations",
        summary.steps,
        summary.stages.success,
        summary.switches,
        prov.steps_checked,
        prov.violations.len()
    );
    Ok(())
}
