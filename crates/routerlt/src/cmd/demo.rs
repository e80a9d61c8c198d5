//! `routerlt demo`: the README's main command — a quick profile of the pick-place reproduction (one seed, small
//! budgets) that prints VLA@10 vs oracle-routed RLT vs RouteRLT with the routing analysis and the report's path.
//! `--toy` instead runs Algorithm 1 with scripted controllers on a toy reach and prints the ownership timeline.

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
    pub run: std::path::PathBuf,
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
    println!("routerlt demo — quick pick-place reproduction (1 seed, demo budgets) into {}", args.run.display());
    let r = super::reproduce::Args {
        task: "pick-place".into(),
        seeds: 1,
        profile: "demo".into(),
        run: Some(args.run.clone()),
        episodes: None,
        protocol: vec![],
        only_seed: None,
        grad_shards: None,
    };
    let out = super::reproduce::reproduce(&r)?;
    super::reproduce::print_summary(&out.report, &["vla@10", "oracle-rlt", "routerlt"]);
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
