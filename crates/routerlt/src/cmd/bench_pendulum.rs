//! `routerlt bench pendulum`: the specialist learner with C = 1 on Pendulum-v1 (known answer).
//!
//! There is no VLA on Pendulum: the reference is zero, λ_ref = 0 and z is the observation. The command prints
//! the mean return of `--eval-episodes` deterministic (mean-action) evaluation episodes; RL Zoo's TD3 reaches
//! −152 ± 90 at 20k steps, and the learner must reach ≥ −200 for most seeds.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_learn::specialist::known_answer::{PendulumOptions, train_pendulum};

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Env steps of training.
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    /// Seed of networks, exploration and initial states.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// C, the chunk length of the specialist.
    #[arg(long, default_value_t = 1)]
    pub chunk: usize,
    /// Δ_b, the anchor stride of the chunk transitions.
    #[arg(long, default_value_t = 1)]
    pub anchor_stride: usize,
    /// Critic updates per env step.
    #[arg(long, default_value_t = 1)]
    pub utd: u32,
    /// Uniform-random steps before learning starts.
    #[arg(long, default_value_t = 1_000)]
    pub learning_starts: u64,
    /// Deterministic evaluation episodes.
    #[arg(long, default_value_t = 10)]
    pub eval_episodes: u32,
    /// Print the result as one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.chunk == 0 || args.anchor_stride == 0 {
        routerlt::usage_bail!("--chunk and --anchor-stride must be ≥ 1");
    }
    if args.eval_episodes == 0 || args.steps == 0 {
        routerlt::usage_bail!("--steps and --eval-episodes must be ≥ 1");
    }
    let cfg = routerlt_sim::SimConfig { render: false, ..Default::default() };
    let mut env = routerlt_sim::make_env("pendulum", &cfg).context("building the pendulum env")?;
    let opts = PendulumOptions {
        steps: args.steps,
        seed: args.seed,
        chunk_len: args.chunk,
        anchor_stride: args.anchor_stride,
        utd: args.utd,
        learning_starts: args.learning_starts,
        eval_episodes: args.eval_episodes,
        ..Default::default()
    };
    let bar = ProgressBar::new(args.steps);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} steps  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    let device = routerlt_learn::default_device();
    let report = train_pendulum(env.as_mut(), &opts, &device, &mut |steps, ret| {
        bar.set_position(steps);
        bar.set_message(format!("last return {ret:.1}"));
    })
    .map_err(|e| anyhow::anyhow!("pendulum training failed: {e}"))?;
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    if args.json {
        let v = serde_json::json!({
            "env": "pendulum", "steps": args.steps, "seed": args.seed, "chunk": args.chunk,
            "anchor_stride": args.anchor_stride, "utd": args.utd, "updates": report.updates,
            "eval_returns": report.eval_returns, "mean_return": report.mean_return, "wall_s": wall,
        });
        println!("{v}");
    } else {
        println!(
            "pendulum seed {} C {}: mean return {:.1} over {} deterministic episodes ({} updates, {:.0} s)",
            args.seed,
            args.chunk,
            report.mean_return,
            report.eval_returns.len(),
            report.updates,
            wall
        );
    }
    Ok(())
}
