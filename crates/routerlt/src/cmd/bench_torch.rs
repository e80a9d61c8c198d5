//! `routerlt bench train-vs-torch`: the specialist update and the generalist's behaviour-cloning step, ours and a
//! PyTorch mirror of the same shapes and algorithm (`scripts/bench-torch/train_ref.py`), alternating round by round
//! in one run, one thread each, so that the ratio is measured side by side on a shared, noisy machine.
//!
//! torch is not a dependency of the project: the command needs a Python with torch (`pip install torch`, the CPU
//! wheel from PyPI) and is told where it is with `--python`.

use anyhow::{Context, bail};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::ControllerId;
use routerlt_learn::replay::{Batch, ReplayBuffer, Source, Transition};
use routerlt_learn::specialist::{Learner, SpecialistConfig};
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{
    ActionHead, DemoEpisode, DemoFrame, DemoSet, Profile, VlaConfig, VlaTrainConfig, config_for, profile_sizes,
    train_vla,
};
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Instant;

/// The PyTorch side, compiled in so that the binary runs it from anywhere.
const SCRIPT: &str = include_str!("../../../../scripts/bench-torch/train_ref.py");

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A Python interpreter with torch installed.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Alternating rounds per workload (each round: ours, then PyTorch, or the reverse on odd rounds).
    #[arg(long, default_value_t = 6)]
    pub rounds: usize,
    /// Specialist updates per round.
    #[arg(long, default_value_t = 60)]
    pub specialist_steps: usize,
    /// Generalist BC steps per round.
    #[arg(long, default_value_t = 12)]
    pub vla_steps: usize,
    /// Only this workload (`specialist` or `vla`).
    #[arg(long)]
    pub only: Option<String>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The default profile's pick-place specialist: d_z 64, q 8 (the pick-place env's proprio), C = 5, d_a = 7.
fn specialist_config() -> SpecialistConfig {
    SpecialistConfig::new(64, 8, 5, vec![-1.0; 7], vec![1.0; 7])
}

/// A batch of 256 drawn from a buffer of seeded random transitions (an update's cost does not depend on them).
fn specialist_batch(cfg: &SpecialistConfig) -> Batch {
    let (ds, c, da) = (cfg.state_dim(), cfg.chunk_len, cfg.action_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut buf = ReplayBuffer::new(ds, c, da, 4096);
    let v = |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    for t in 0..4096 {
        let tr = Transition {
            t,
            state: v(ds, &mut rng),
            reference: v(c * da, &mut rng),
            actions: v(c * da, &mut rng),
            controllers: vec![ControllerId(1); c],
            rewards: v(c, &mut rng),
            done: t % 50 == 0,
            next_state: v(ds, &mut rng),
            next_reference: v(c * da, &mut rng),
            source: Source::Online,
        };
        buf.push(tr).expect("transitions match the buffer's shapes");
    }
    buf.sample(cfg.batch_size, &mut rng, cfg.gamma, &cfg.action_low, &cfg.action_high)
}

/// Four episodes of 60 seeded random frames in the default profile's layout (a BC step's cost does not depend on
/// the pixel values), as `benches/vla_train.rs`.
fn demos() -> DemoSet {
    let size = profile_sizes(Profile::Default).0;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut set = DemoSet::new(vec!["agentview".into(), "wrist".into()], size, 8, 7);
    for e in 0..4 {
        let frames = (0..60)
            .map(|_| DemoFrame {
                images: (0..2).map(|_| (0..size * size * 3).map(|_| rng.random::<u8>()).collect()).collect(),
                state: (0..8).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                action: (0..7).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
            })
            .collect();
        let task = format!("pick up the item {e} and place it in the basket");
        set.push(DemoEpisode { task, frames }).expect("frames match the layout");
    }
    set
}

/// The default profile's generalist as `reproduce` trains it: regression head, H = 50, 5 actions per query.
fn vla_config(demos: &DemoSet, tok: &Tokenizer) -> VlaConfig {
    let mut cfg = config_for(demos, tok, Profile::Default, ActionHead::Regression, 50);
    cfg.actions_per_query = 5;
    cfg
}

const VLA_BATCH: usize = 32;
const VLA_LR: f64 = 2e-3;

/// The PyTorch child: started once (torch's import is slow), then asked for one round at a time.
struct Torch {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: BufReader<std::process::ChildStdout>,
}

impl Torch {
    fn start(python: &str, config: &std::path::Path) -> anyhow::Result<(Self, serde_json::Value)> {
        let mut child = Command::new(python)
            .arg("-c")
            .arg(SCRIPT)
            .arg(config)
            .env("OMP_NUM_THREADS", "1")
            .env("MKL_NUM_THREADS", "1")
            .env("OMP_WAIT_POLICY", "PASSIVE")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {python} (needs torch: `pip install torch`)"))?;
        let stdin = child.stdin.take().context("child stdin")?;
        let stdout = BufReader::new(child.stdout.take().context("child stdout")?);
        let mut me = Self { child, stdin, stdout };
        let hello = me.read().with_context(|| format!("{python} did not start the PyTorch reference"))?;
        Ok((me, hello))
    }

    fn read(&mut self) -> anyhow::Result<serde_json::Value> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("the PyTorch reference exited (its error is above)");
        }
        Ok(serde_json::from_str(&line)?)
    }

    /// Seconds for `steps` steps of `workload`.
    fn round(&mut self, workload: &str, steps: usize) -> anyhow::Result<f64> {
        writeln!(self.stdin, "{workload} {steps}")?;
        self.stdin.flush()?;
        let v = self.read()?;
        v["secs"].as_f64().context("the reference's answer has no `secs`")
    }
}

impl Drop for Torch {
    fn drop(&mut self) {
        // Closing stdin ends the reference's read loop.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Steps/s of both sides per round, in round order.
#[derive(serde::Serialize)]
struct Series {
    workload: &'static str,
    unit: &'static str,
    routerlt: Vec<f64>,
    torch: Vec<f64>,
}

impl Series {
    /// Per-round ratios ours / PyTorch (each from the two adjacent measurements of one round).
    fn ratios(&self) -> Vec<f64> {
        self.routerlt.iter().zip(&self.torch).map(|(a, b)| a / b).collect()
    }
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.rounds == 0 || args.specialist_steps == 0 || args.vla_steps < 2 {
        routerlt::usage_bail!("--rounds and --specialist-steps must be ≥ 1 and --vla-steps ≥ 2");
    }
    let (do_spec, do_vla) = match args.only.as_deref() {
        None => (true, true),
        Some("specialist") => (true, false),
        Some("vla") => (false, true),
        Some(o) => routerlt::usage_bail!("--only {o}: expected `specialist` or `vla`"),
    };
    let spec_cfg = specialist_config();
    let batch = specialist_batch(&spec_cfg);
    let demos = demos();
    let tok = Tokenizer::build(demos.tasks(), None);
    let vla_cfg = vla_config(&demos, &tok);

    let dir = tempfile_dir()?;
    let config_path = dir.join("config.json");
    let config = serde_json::json!({
        "specialist": spec_cfg,
        "specialist_batch": {
            "state": batch.state, "reference": batch.reference, "action": batch.action,
            "reward_sum": batch.reward_sum, "bootstrap": batch.bootstrap,
            "next_state": batch.next_state, "next_reference": batch.next_reference,
        },
        "vla": vla_cfg,
        "vla_batch_size": VLA_BATCH,
        "vla_lr": VLA_LR,
    });
    std::fs::write(&config_path, serde_json::to_vec(&config)?)
        .with_context(|| format!("writing {}", config_path.display()))?;
    // The reference reads its config at start; the folder goes whether or not it started.
    let started = Torch::start(&args.python, &config_path);
    let _ = std::fs::remove_dir_all(&dir);
    let (mut torch, hello) = started?;

    let device = routerlt_learn::default_device();
    let mut learner = Learner::new(spec_cfg.clone(), &device)?;
    let ours_spec = |learner: &mut Learner, n: usize| {
        let t = Instant::now();
        for _ in 0..n {
            std::hint::black_box(learner.update(&batch));
        }
        n as f64 / t.elapsed().as_secs_f64()
    };
    // Steps 2..=n of a fresh `train_vla` (its samples/s counts the first step, which allocates the optimizer
    // state): samples/s of the steady state.
    let ours_vla = |n: usize| -> anyhow::Result<f64> {
        let tc = VlaTrainConfig { steps: n, batch_size: VLA_BATCH, lr: VLA_LR, seed: 0, grad_shards: 1 };
        let mut first = None;
        let mut last = None;
        train_vla(vla_cfg.clone(), tok.clone(), &demos, None, &tc, &device, |step, _| {
            let now = Instant::now();
            if step == 1 {
                first = Some(now);
            }
            last = Some(now);
        })?;
        let (a, b) = (first.context("no step ran")?, last.context("no step ran")?);
        Ok(((n - 1) * VLA_BATCH) as f64 / (b - a).as_secs_f64())
    };

    let mut series = Vec::new();
    if do_spec {
        // Warm-up of both sides: allocator, optimizer state, the actor's first step.
        ours_spec(&mut learner, 4);
        torch.round("specialist", 4)?;
        let mut s = Series { workload: "specialist", unit: "updates/s", routerlt: vec![], torch: vec![] };
        for r in 0..args.rounds {
            let n = args.specialist_steps;
            let mut t = || torch.round("specialist", n).map(|secs| n as f64 / secs);
            if r % 2 == 0 {
                s.routerlt.push(ours_spec(&mut learner, n));
                s.torch.push(t()?);
            } else {
                s.torch.push(t()?);
                s.routerlt.push(ours_spec(&mut learner, n));
            }
        }
        series.push(s);
    }
    if do_vla {
        ours_vla(2)?;
        torch.round("vla", 2)?;
        let mut s = Series { workload: "vla", unit: "samples/s", routerlt: vec![], torch: vec![] };
        for r in 0..args.rounds {
            let n = args.vla_steps;
            // The reference times all n steps of its warm model; ours times n − 1 after a fresh model's first.
            let mut t = || torch.round("vla", n - 1).map(|secs| ((n - 1) * VLA_BATCH) as f64 / secs);
            if r % 2 == 0 {
                s.routerlt.push(ours_vla(n)?);
                s.torch.push(t()?);
            } else {
                s.torch.push(t()?);
                s.routerlt.push(ours_vla(n)?);
            }
        }
        series.push(s);
    }

    if args.json {
        let out: Vec<_> = series
            .iter()
            .map(|s| {
                let r = s.ratios();
                serde_json::json!({
                    "workload": s.workload, "unit": s.unit, "routerlt": s.routerlt, "torch": s.torch,
                    "ratio": r, "ratio_median": median(&r),
                    "ratio_min": r.iter().copied().fold(f64::INFINITY, f64::min),
                    "ratio_max": r.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                })
            })
            .collect();
        println!("{}", serde_json::json!({ "reference": hello, "workloads": out }));
        return Ok(());
    }
    println!(
        "PyTorch {} ({} thread, CPU capability {}), {} alternating rounds",
        hello["torch"].as_str().unwrap_or("?"),
        hello["threads"],
        hello["capability"].as_str().unwrap_or("?"),
        args.rounds
    );
    for s in &series {
        let r = s.ratios();
        println!(
            "{:<10} routerlt {:>7.1} {u}  PyTorch {:>7.1} {u}  ratio routerlt/PyTorch median {:.3} (rounds {:.3}–{:.3})",
            s.workload,
            median(&s.routerlt),
            median(&s.torch),
            median(&r),
            r.iter().copied().fold(f64::INFINITY, f64::min),
            r.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            u = s.unit,
        );
    }
    Ok(())
}

/// A fresh private directory for the config the reference reads.
fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("routerlt-bench-torch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(python: &str, only: Option<&str>) -> Args {
        Args {
            python: python.into(),
            rounds: 1,
            specialist_steps: 1,
            vla_steps: 2,
            only: only.map(String::from),
            json: false,
        }
    }

    #[test]
    fn a_bad_workload_is_a_usage_error() {
        let e = run(args("python3", Some("both"))).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some() && e.to_string().contains("--only both"));
    }

    #[test]
    fn a_missing_interpreter_says_what_is_needed_and_leaves_no_temporary_folder() {
        let e = run(args("/nonexistent/python-for-routerlt", Some("specialist"))).unwrap_err();
        assert!(format!("{e:#}").contains("needs torch"), "{e:#}");
        let dir = std::env::temp_dir().join(format!("routerlt-bench-torch-{}", std::process::id()));
        assert!(!dir.exists(), "{} was left behind", dir.display());
    }
}
