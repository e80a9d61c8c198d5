//! The report's figures, from a finished run directory: stage survival with Wilson whiskers, the ownership
//! timeline of a representative episode (re-run deterministically to capture camera frames at each switch), and
//! the learning curves every stage wrote.

use super::components::{Protocol, build, held_out_episodes};
use super::evaluate::stage_names;
use super::method::Method;
use super::plots::{self, SurvivalSeries, SwitchFrame};
use super::report::Report;
use routerlt_core::{ControllerId, Runtime};
use std::path::{Path, PathBuf};

/// Stage survival over all seeds of each method (counts summed over seeds).
pub fn survival(report: &Report, out: &Path, title: &str) -> anyhow::Result<Vec<PathBuf>> {
    let mut series: Vec<SurvivalSeries> = Vec::new();
    let stages = stage_names(&report.task);
    for m in &report.methods {
        let pos = match series.iter().position(|s| s.label == m.method) {
            Some(p) => p,
            None => {
                let mut st: Vec<(String, u64, u64)> = stages.iter().map(|(n, _)| (n.to_string(), 0, 0)).collect();
                st.push(("full task".into(), 0, 0));
                series.push(SurvivalSeries { label: m.method.clone(), stages: st });
                series.len() - 1
            }
        };
        let s = &mut series[pos];
        for (name, k, n) in s.stages.iter_mut() {
            *k += if name == "full task" {
                m.successes
            } else {
                m.stage_successes.get(name.as_str()).copied().unwrap_or(0)
            };
            *n += m.episodes;
        }
    }
    plots::stage_survival(out, title, &series)
}

/// Re-run one held-out episode of `method` (deterministic: same seed → same episode) and plot its ownership
/// timeline with the agent-view frame at every switch. Picks the first successful episode, else the first.
pub fn timeline(
    report: &Report,
    run_seed_dir: &Path,
    method: Method,
    seed: u64,
    protocol: Option<&str>,
    out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    let name = method.to_string();
    let Some(entry) = report.methods.iter().find(|m| m.method == name && m.seed == seed) else {
        anyhow::bail!("no {name} entry for seed {seed}");
    };
    let task: routerlt_sim::Task = report.task.parse()?;
    let mut env = task.make_env(&routerlt_sim::SimConfig::default())?;
    let spec = env.spec().clone();
    let proto = Protocol::for_task(task, spec.control_hz);
    // An entry of 0 episodes (a cached report from before `--episodes 0` was refused) has nothing to show.
    let Some(&first_seed) = entry.episode_seeds.first() else {
        anyhow::bail!("the {name} entry for seed {seed} holds no episodes");
    };
    let episodes = held_out_episodes(task, entry.episode_seeds.len(), first_seed, protocol);
    // The traces tell which episode to show without re-running them all: the first success, else the first
    // episode in which a specialist held control, else episode 0.
    let embedded = crate::pipeline::report::embedded_env(task.name());
    let trace_path = run_seed_dir.join("traces").join(crate::pipeline::eval::trace_name(
        &name,
        protocol,
        seed,
        &embedded,
        task.name(),
    ));
    let (mut first_success, mut first_switch) = (None, None);
    if let Ok(t) = std::fs::read_to_string(&trace_path) {
        for v in t.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()) {
            let ep = v["episode"].as_u64();
            if first_switch.is_none() && v["controller"].as_u64().unwrap_or(0) != 0 {
                first_switch = ep;
            }
            if first_success.is_none()
                && v["done"].as_bool() == Some(true)
                && v["reward"].as_f64().unwrap_or(0.0) > 0.0
            {
                first_success = ep;
            }
        }
    }
    let pick = first_success.or(first_switch).unwrap_or(0) as usize;
    let (seed_ep, opts) = episodes[pick.min(episodes.len() - 1)].clone();
    let (mut comps, cfg) = build(method, run_seed_dir, task, &spec, &proto, &routerlt_learn::default_device())?;
    let mut rt = Runtime::new(cfg)?;
    let (mut controllers, mut labels, mut frames) = (Vec::new(), Vec::new(), Vec::new());
    let mut prev = ControllerId::GENERALIST;
    comps.run_episode(env.as_mut(), &mut rt, seed_ep, &opts, &mut |ctx| {
        let c = ctx.output.controller;
        if c != prev
            && let Some(img) = ctx.observation.images.first()
        {
            frames.push(SwitchFrame { t: controllers.len(), to: c, image: img.clone() });
        }
        prev = c;
        controllers.push(c);
        labels.push(ctx.info.privileged_phase.map_or(ControllerId::GENERALIST, |p| spec.controller_of_phase(p)));
        true
    })?;
    let title = format!("{name}, seed {seed}, held-out episode {pick} (reset seed {seed_ep})");
    plots::ownership_timeline(out, &title, &controllers, &labels, &frames)
}

fn read_csv(path: &Path, column: &str) -> Option<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let col = header.iter().position(|h| *h == column)?;
    Some(
        lines
            .filter_map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                Some((f.first()?.parse().ok()?, f.get(col)?.parse().ok()?))
            })
            .collect(),
    )
}

/// Learning curves of one seed: generalist and encoder losses, specialist success rates, router AUPRC.
pub fn learning_curves(seed_dir: &Path, out_stem: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut losses = Vec::new();
    for (name, file, col) in
        [("generalist BC", "vla/loss.csv", "train"), ("RL-token encoder", "encoder/loss.csv", "train")]
    {
        if let Some(s) = read_csv(&seed_dir.join(file), col) {
            losses.push((name.to_string(), s.into_iter().map(|(x, y)| (x, y.max(1e-12).log10())).collect()));
        }
    }
    if !losses.is_empty() {
        let stem = out_stem
            .with_file_name(format!("{}-losses", out_stem.file_name().unwrap_or_default().to_string_lossy()));
        files.extend(plots::curves(&stem, "training losses", "gradient step", "log10 loss", &losses)?);
    }
    let mut rl = Vec::new();
    if let Ok(rd) = std::fs::read_dir(seed_dir) {
        let mut dirs: Vec<_> = rd.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        dirs.sort();
        for d in dirs {
            let n = d.file_name().unwrap_or_default().to_string_lossy().to_string();
            if let Some(phase) = n.strip_prefix("specialist-").and_then(|p| p.strip_suffix(".train"))
                && let Some(s) = read_csv(&d.join("curve.csv"), "success_rate_20")
            {
                rl.push((format!("π {phase}"), s));
            }
        }
    }
    if !rl.is_empty() {
        let stem = out_stem
            .with_file_name(format!("{}-specialists", out_stem.file_name().unwrap_or_default().to_string_lossy()));
        files.extend(plots::curves(&stem, "specialist online training", "episode", "success rate (last 20)", &rl)?);
    }
    Ok(files)
}
