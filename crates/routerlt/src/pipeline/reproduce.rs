//! The paper's experiments end to end (`routerlt reproduce --task pick-place|cable-insertion`).
//!
//! Per training seed, into `RUN/seed<S>/`: demonstrations → generalist (BC) → RL-token encoders (image +
//! language, and image only) → specialists (one per critical phase; the full-trajectory ablation; the image-only
//! variant) → routing labels under privileged routing → routers → evaluation of every method on the same
//! held-out episodes in the same order. Then `RUN/report.json`, `RUN/report.md` and plots. Every stage is cached
//! by a hash of its configuration, so a re-run skips what is complete and a killed run resumes.

use crate::pipeline::collect::{self, EntriesStage, RoutingStage};
use crate::pipeline::components::{PICK_PLACE_EVAL_ITEMS, Protocol};
use crate::pipeline::demos::{self, DemosStage};
use crate::pipeline::eval::{self, EvalStage};
use crate::pipeline::method::Method;
use crate::pipeline::profile::{Profile, VLA_HORIZON};
use crate::pipeline::report::{self, Report};
use crate::pipeline::run_dir::RunDir;
use crate::pipeline::stages::StageRunner;
use crate::pipeline::train::encoder::{self, EncoderStage};
use crate::pipeline::train::router::{self, RouterStage, UNAVAILABLE};
use crate::pipeline::train::specialist::{self, SpecialistStage};
use crate::pipeline::train::vla::{self, VlaStage};
use crate::usage_bail;
use anyhow::Context;
use routerlt_sim::Task;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The stage's typed configuration (what the command's flags and `reproduce` build). Its serde form, with the
/// paths and the switches that do not change the artifact skipped, is the stage's cache key.
#[derive(Debug, Clone)]
pub struct ReproduceStage {
    /// pick-place | cable-insertion.
    pub task: routerlt_sim::Task,
    /// Training seeds (0 … N−1).
    pub seeds: u64,
    /// Budget profile: a name of [`Profile::NAMES`], or else the path of a profile JSON file.
    pub profile: String,
    /// Run directory (default runs/<task>-<name>, the profile's name).
    pub run: Option<PathBuf>,
    /// Held-out evaluation episodes (overrides the profile).
    pub episodes: Option<usize>,
    /// Cable-insertion protocols to evaluate (default both).
    pub protocol: Vec<String>,
    /// Train and evaluate only this training seed (of 0 … seeds−1), so that seeds can run as separate processes
    /// on separate cores; the report still aggregates every seed that has results.
    pub only_seed: Option<u64>,
    /// Gradient shards per step of the generalist and the encoder, one thread each (overrides the profile).
    /// Faster on several cores; the trained weights, and so the tables, depend on the count.
    pub grad_shards: Option<usize>,
    /// Skip Table II's ablation rows (the image-only encoder, specialist and router; the full-trajectory
    /// specialist): their stages are not run and their rows are not evaluated.
    pub no_ablations: bool,
}

/// What a reproduction produced.
pub struct Outcome {
    /// The run directory.
    pub run: PathBuf,
    /// The final report.
    pub report: Report,
}

/// Why a method cannot be evaluated in `seed_dir`, if it cannot.
fn unavailable(seed_dir: &Path, m: Method) -> Option<String> {
    let dir = match m {
        Method::RouterLt => RunDir::new(seed_dir).router(),
        Method::RouterLtImageOnly => RunDir::new(seed_dir).image_only().router(),
        Method::RouterLtRelabel => RunDir::new(seed_dir).router_relabel(),
        _ => return None,
    };
    let text = std::fs::read_to_string(dir.join(UNAVAILABLE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some(v["reason"].as_str().unwrap_or("unavailable").to_string())
}

fn stage_seed(seed: u64, stage: u64) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(stage * 7_919)
}

/// Run the whole pipeline.
pub fn reproduce(args: &ReproduceStage) -> anyhow::Result<Outcome> {
    let mut prof = match Profile::resolve(&args.profile) {
        Ok(p) => p,
        Err(e) => usage_bail!("--profile {}: {e}", args.profile),
    };
    if let Some(n) = args.episodes {
        if n == 0 || n > 100_000 {
            usage_bail!("--episodes {n}: must be in 1..=100000");
        }
        prof.eval_episodes = n;
    }
    if let Some(g) = args.grad_shards {
        if g == 0 || g > 32 {
            usage_bail!("--grad-shards {g}: must be in 1..=32 (the generalist's batch size)");
        }
        prof.grad_shards = g;
    }
    if args.no_ablations {
        (prof.image_only, prof.full_trajectory) = (false, false);
    }
    if !args.task.is_manipulation() {
        usage_bail!("--task {:?}: expected pick-place or cable-insertion", args.task);
    }
    if let Some(s) = args.only_seed
        && s >= args.seeds
    {
        usage_bail!("--only-seed {s}: must be below --seeds {}", args.seeds);
    }
    let cable = args.task == Task::CableInsertion;
    let run = args.run.clone().unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}", args.task, prof.name)));
    // A run of another task would get this task's entries mixed into its reports: refuse before touching it.
    let reports = std::iter::once(run.join("report.json")).chain((0..args.seeds).flat_map(|s| {
        ["report.json", "report-operator-aligned.json", "report-autonomous.json"]
            .map(|f| run.join(format!("seed{s}")).join(f))
    }));
    for path in reports {
        if let Some(r) = eval::read_report(&path).ok().flatten()
            && r.task != args.task.name()
        {
            usage_bail!(
                "--task {}: {} holds results of {}; reproduce that task, or use another --run",
                args.task,
                path.display(),
                r.task
            );
        }
    }
    std::fs::create_dir_all(&run)?;
    let started = Instant::now();
    let env = args.task.make_env(&routerlt_sim::SimConfig::default())?;
    let spec = env.spec().clone();
    drop(env);
    let proto = Protocol::for_task(args.task, spec.control_hz);
    let protocols: Vec<Option<String>> = if !cable {
        vec![None]
    } else if args.protocol.is_empty() {
        vec![Some("operator-aligned".into()), Some("autonomous".into())]
    } else {
        args.protocol.iter().cloned().map(Some).collect()
    };
    let mut all_timings = Vec::new();
    for seed in (0..args.seeds).filter(|s| args.only_seed.is_none_or(|o| o == *s)) {
        let sd = run.join(format!("seed{seed}"));
        let mut st = StageRunner::new(&sd)?;
        println!("== seed {seed}: {}", sd.display());
        train_seed(&mut st, args, &prof, &proto, &spec.critical_phases, seed)?;
        // Evaluation.
        for protocol in &protocols {
            let tag = protocol.as_deref().map(|p| format!("-{p}")).unwrap_or_default();
            let report_path = sd.join(format!("report{tag}.json"));
            let methods: Vec<Method> = Method::table_order()
                .into_iter()
                .filter(|m| match m {
                    Method::RouterLtImageOnly => prof.image_only && !cable,
                    Method::RouterLtRelabel => prof.relabel_rounds > 0,
                    Method::FullTrajectoryRl => prof.full_trajectory && !cable,
                    // Cable compares one cadence: VLA@10 is the routed methods' generalist (C_VLA = 10).
                    Method::Vla(5) => !cable,
                    _ => true,
                })
                .collect();
            evaluate_methods(
                &mut st,
                &sd,
                args.task,
                &methods,
                &prof,
                seed,
                protocol.as_ref(),
                &proto,
                &report_path,
            )?;
            // Isolated evaluations, router bypassed, from the states the generalist's own rollouts hand over
            // (issue 18: an entry the scripted expert produces is one the generalist nearly always solves).
            for phase in if cable { &["pickup", "insertion"][..] } else { &["pickup"][..] } {
                isolated_from_handovers(
                    &mut st,
                    &sd,
                    args.task,
                    &prof,
                    seed,
                    phase,
                    protocol.as_deref(),
                    &report_path,
                )?;
            }
            if cable {
                // And from the env's standardized insertion entry — the scripted expert's grasp at the
                // operator-aligned pre-insertion pose, the entry of the paper's isolated figure — for comparison.
                for method in [Method::Vla(10), Method::OracleRlt] {
                    let entry_state = "insertion";
                    let cfg = (entry_state, method.to_string(), &prof.eval_episodes, protocol, "standardized");
                    st.run(&format!("isolated{tag}-{entry_state}-standardized-{method}"), &cfg, |_| {
                        let a = eval_args(
                            &sd,
                            method,
                            args.task,
                            prof.eval_episodes,
                            seed,
                            protocol.clone(),
                            Some(entry_state.into()),
                            prof.image_size,
                        );
                        eval::evaluate_method(&a)?.record(&report_path, args.task.name(), true).map(drop)
                    })?;
                }
            }
        }
        all_timings.extend(st.timings.iter().map(|t| (seed, t.clone())));
    }
    // Aggregate over seeds and write the report.
    let mut combined = Report { task: args.task.to_string(), profile: prof.name.clone(), ..Default::default() };
    let mut md = String::new();
    // The seeds whose reports were read: a run of `--only-seed 0` out of 3 says so in its title.
    let mut reported = std::collections::BTreeSet::new();
    for protocol in &protocols {
        let tag = protocol.as_deref().map(|p| format!("-{p}")).unwrap_or_default();
        let mut per = Report {
            task: args.task.to_string(),
            profile: prof.name.clone(),
            protocol: protocol.clone(),
            ..Default::default()
        };
        for seed in 0..args.seeds {
            if let Some(r) = eval::read_report(&run.join(format!("seed{seed}")).join(format!("report{tag}.json")))?
            {
                reported.insert(seed);
                per.methods.extend(r.methods);
                per.isolated.extend(r.isolated);
                per.skipped.extend(r.skipped);
            }
        }
        // The tables and figures are the embedded benchmark's; entries evaluated elsewhere (`eval --env`) get a
        // table of their own per env, and all of them stay in report.json with their `env`.
        let embedded = report::embedded_env(args.task.name());
        let here = per.of_env(&embedded);
        let (pooled, not_pooled) = if report::seed_count(&here.methods) > 1 {
            pool_over_seeds(&run, &here, protocol.as_deref())
        } else {
            Default::default()
        };
        let pooled_md = (!pooled.is_empty() || !not_pooled.is_empty())
            .then(|| report::pooled_routing_markdown(&pooled, &not_pooled, proto.delta_r));
        write_markdown_section(&mut md, &here, protocol.as_deref(), cable, pooled_md.as_deref());
        write_figures(&mut md, &here, &run, &tag, protocol.as_deref());
        for env in per.other_envs(&embedded) {
            let _ = writeln!(md, "\n### Evaluated on {env}\n");
            let other = per.of_env(&env);
            md.push_str(&if cable {
                report::cable_markdown(&other.methods)
            } else {
                report::table2_markdown(&other.methods).replace("embedded benchmark", &env)
            });
        }
        let tagged = |mut m: report::MethodReport| {
            if let Some(p) = protocol {
                m.method = format!("{}@{p}", m.method);
            }
            m
        };
        combined.methods.extend(per.methods.into_iter().map(tagged));
        combined.pooled_routing.extend(pooled.into_iter().map(|mut p| {
            if let Some(pr) = protocol {
                p.method = format!("{}@{pr}", p.method);
            }
            p
        }));
        // The isolated rows too: cable's replayed handovers differ per protocol.
        combined.isolated.extend(per.isolated.into_iter().map(tagged));
        combined.skipped.extend(per.skipped.into_iter().map(|mut s| {
            if let Some(p) = protocol {
                s.method = format!("{}@{p}", s.method);
            }
            s
        }));
    }
    let seeds = if reported.len() as u64 == args.seeds {
        format!("{} seed(s)", args.seeds)
    } else if reported.is_empty() {
        format!("seed(s) none of {}", args.seeds)
    } else {
        let list: Vec<String> = reported.iter().map(u64::to_string).collect();
        format!("seed(s) {} of {}", list.join(", "), args.seeds)
    };
    md.insert_str(0, &format!("# RouteRLT reproduction — {} ({} profile, {seeds})\n\n", args.task, prof.name));
    md.push_str(&specialists_markdown(&run, args.seeds));
    md.push_str(&stabilizer_markdown(&run, args.seeds));
    md.push_str(&relabel_markdown(&run, args.seeds));
    let _ = writeln!(
        md,
        "\n## Stage timings\n\nWall time and the process's peak RSS when each stage ran (a cached stage shows what \
         its marker recorded).\n\n| seed | stage | this invocation | wall (s) | peak RSS (MiB) |\n|---|---|---|---|---|"
    );
    for (seed, t) in &all_timings {
        let (wall, rss) = match t.of_run() {
            Some((w, r)) => (format!("{w:.1}"), r.map_or("–".into(), |m| format!("{m:.0}"))),
            None => ("–".into(), "–".into()),
        };
        let _ = writeln!(md, "| {seed} | {} | {} | {wall} | {rss} |", t.name, if t.ran { "ran" } else { "cached" });
    }
    let _ = writeln!(md, "\nTotal wall time of this invocation: {:.1} s.", started.elapsed().as_secs_f64());
    routerlt_data::atomic::write_atomic(
        run.join("report.json"),
        serde_json::to_string_pretty(&combined)?.as_bytes(),
    )?;
    routerlt_data::atomic::write_atomic(run.join("report.md"), md.as_bytes())?;
    Ok(Outcome { run, report: combined })
}

/// Evaluate `methods` on the held-out episodes of `task` (each a cached stage), merging their entries into
/// `report_path`; a method whose stage was unavailable (no router) is recorded as skipped with the reason.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_methods(
    st: &mut StageRunner,
    sd: &Path,
    task: Task,
    methods: &[Method],
    prof: &Profile,
    seed: u64,
    protocol: Option<&String>,
    proto: &Protocol,
    report_path: &Path,
) -> anyhow::Result<()> {
    let tag = protocol.map(|p| format!("-{p}")).unwrap_or_default();
    for &m in methods {
        if let Some(reason) = unavailable(sd, m) {
            let skip = report::Skipped { method: m.to_string(), seed, reason };
            eval::update_report(report_path, task.name(), |r| {
                r.skipped.retain(|x| !(x.method == skip.method && x.seed == seed));
                r.skipped.push(skip);
            })?;
            continue;
        }
        let cfg = (m.to_string(), &prof.eval_episodes, protocol, proto);
        st.run(&format!("eval{tag}-{m}"), &cfg, |_| {
            let a = eval_args(sd, m, task, prof.eval_episodes, seed, protocol.cloned(), None, prof.image_size);
            eval::evaluate_method(&a)?.record(report_path, task.name(), false).map(drop)
        })?;
    }
    Ok(())
}

/// Isolated evaluation of `phase`: its specialist (oracle-rlt) vs VLA@10 from the entries the generalist's own
/// rollouts produce (recorded on entry seeds under `protocol` and replayed up to the handover), router bypassed,
/// the same entry list for both. Pick-place's pickup stages keep their names (`entries-pickup`,
/// `isolated-pickup-<method>`); cable's carry the protocol (`entries-<protocol>-<phase>`).
#[allow(clippy::too_many_arguments)]
pub fn isolated_from_handovers(
    st: &mut StageRunner,
    sd: &Path,
    task: Task,
    prof: &Profile,
    seed: u64,
    phase: &str,
    protocol: Option<&str>,
    report_path: &Path,
) -> anyhow::Result<()> {
    let tag = protocol.map(|p| format!("-{p}")).unwrap_or_default();
    let name = format!("entries{tag}-{phase}");
    let entries = sd.join(&name).join("entries.json");
    let ecfg = EntriesStage {
        // A fresh stage folder; a re-run of the stage replaces its own file.
        force: true,
        run: sd.to_path_buf(),
        task,
        phase: phase.into(),
        // Cable's generalist reaches insertion in about half its episodes: up to 4× the episodes for the same
        // number of entry states. Pick-place's pickup entries stay one per episode (and keep their stage key).
        episodes: prof.eval_episodes as u32 * if task == Task::CableInsertion { 4 } else { 1 },
        entries: (task == Task::CableInsertion).then_some(prof.eval_episodes as u32),
        image_size: prof.image_size,
        protocol: protocol.map(String::from),
        out: Some(entries.clone()),
    };
    // The entries' format: item-frame x, y, z and yaw, with the item, reset seed and options and entry step of each.
    let key = (stage_config(&ecfg)?, "offsets: item-frame x, y, z, yaw; items; seeds, steps, reset options");
    st.run(&name, &key, |_| collect::entries(&ecfg))?;
    let recorded: crate::pipeline::entries::EntryStates = serde_json::from_str(
        &std::fs::read_to_string(&entries).with_context(|| format!("reading {}", entries.display()))?,
    )
    .with_context(|| format!("parsing {}", entries.display()))?;
    for method in [Method::Vla(10), Method::OracleRlt] {
        if recorded.offsets.is_empty() {
            // A generalist that never enters the phase hands over no state to start from.
            let skip = report::Skipped {
                method: format!("{method}-entry-{phase}"),
                seed,
                reason: format!(
                    "isolated {phase}: VLA@10 entered {phase} in none of {} entry episodes",
                    recorded.episodes
                ),
            };
            eval::update_report(report_path, task.name(), |r| {
                r.skipped.retain(|x| !(x.method == skip.method && x.seed == seed));
                r.skipped.push(skip);
            })?;
            continue;
        }
        // Every recorded entry once (a replayed entry is one deterministic episode; repeating it adds nothing).
        let n = prof.eval_episodes.min(recorded.seeds.len());
        let cfg = (phase, method.to_string(), &n, "replayed-entries");
        st.run(&format!("isolated{tag}-{phase}-{method}"), &cfg, |_| {
            let mut a = eval_args(
                sd,
                method,
                task,
                n,
                seed,
                protocol.map(String::from),
                Some(phase.into()),
                prof.image_size,
            );
            a.entry_offsets = Some(entries.clone());
            a.entry_mode = crate::pipeline::entries::EntryMode::Replay;
            eval::evaluate_method(&a)?.record(report_path, task.name(), true).map(drop)
        })?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn eval_args(
    run: &Path,
    method: Method,
    task: Task,
    episodes: usize,
    seed: u64,
    protocol: Option<String>,
    entry_state: Option<String>,
    image_size: u32,
) -> EvalStage {
    EvalStage {
        run: run.to_path_buf(),
        method: method.to_string(),
        task,
        episodes,
        episode_seed: 1_000_000_000_000,
        seed,
        protocol,
        entry_state,
        entry_offsets: None,
        entry_mode: crate::pipeline::entries::EntryMode::Replay,
        image_size,
        workers: 0,
    }
}

fn train_seed(
    st: &mut StageRunner,
    args: &ReproduceStage,
    prof: &Profile,
    proto: &Protocol,
    critical: &[String],
    seed: u64,
) -> anyhow::Result<()> {
    let sd = st.dir().to_path_buf();
    // The ablations belong to Table II (pick-place); the cable experiment compares VLA, oracle-RLT and RouteRLT.
    let pick_place = args.task == Task::PickPlace;
    let (with_image_only, with_full) = (prof.image_only && pick_place, prof.full_trajectory && pick_place);
    let demos = RunDir::new(&sd).demos();
    let noise = if args.task == Task::CableInsertion { prof.cable_demo_noise } else { prof.demo_noise };
    let demo_args = demo_args(args.task, prof, noise, stage_seed(seed, 1), &demos);
    // The demonstrations' key is their typed configuration (DART and the items included) and the benchmark's
    // revision; every later stage's key chains it.
    st.run("demos", &(&demo_args, routerlt_sim::BENCHMARK_REVISION), |_| collect_demos(&demo_args))?;
    let vla_args = VlaStage {
        // The stage runner hands each stage a fresh folder of its own.
        force: true,
        allow_out_of_range: false,
        data: demos.clone(),
        out: RunDir::new(&sd).vla(),
        profile: prof.vla_profile,
        head: vla::Head::Regression,
        horizon: VLA_HORIZON,
        actions_per_query: prof.vla_actions_per_query,
        keypoint_hidden: prof.vla_keypoint_hidden,
        keypoint_activation: if prof.vla_keypoint_relu {
            vla::KeypointActivationArg::Relu
        } else {
            vla::KeypointActivationArg::Gelu
        },
        steps: prof.vla_steps,
        batch_size: 32,
        lr: prof.vla_lr,
        grad_shards: prof.grad_shards,
        seed: stage_seed(seed, 2),
        val_episodes: 0,
        max_episodes: None,
        dagger_rounds: prof.vla_dagger_rounds,
        dagger_episodes: prof.vla_dagger_episodes,
        dagger_steps: Some(prof.vla_dagger_steps),
        task: Some(args.task),
        c_vla: 10,
    };
    let key = stage_config(&vla_args)?;
    st.run("vla", &key, |_| vla::run(&vla_args))?;
    for image_only in [false, true] {
        if image_only && !with_image_only {
            continue;
        }
        let name = if image_only { "encoder-image-only" } else { "encoder" };
        let a = EncoderStage {
            // The stage runner hands each stage a fresh folder of its own.
            force: true,
            vla: RunDir::new(&sd).vla(),
            data: demos.clone(),
            out: sd.join(name),
            image_only,
            d_z: 64,
            steps: prof.encoder_steps,
            batch_size: 64,
            lr: 1e-3,
            seed: stage_seed(seed, 3),
            max_frames: 8000,
            val_episodes: 1.min(prof.demo_episodes.saturating_sub(1)),
            grad_shards: prof.grad_shards,
            keypoint_weight: 1.0,
        };
        let key = stage_config(&a)?;
        st.run(name, &key, |_| encoder::run(&a))?;
    }
    // The image-only ablation is a sibling run: the same generalist, the image-only encoder, and its own
    // specialist, routing labels and router, so every downstream consumer of z_t sees the same representation.
    let mut roots = vec![(sd.clone(), String::new())];
    if with_image_only {
        let io = RunDir::new(&sd).image_only().root().to_path_buf();
        std::fs::create_dir_all(&io)?;
        link(&RunDir::new(&io).vla(), Path::new("../vla"))?;
        link(&RunDir::new(&io).encoder(), Path::new("../encoder-image-only"))?;
        roots.push((io, "image-only/".into()));
    }
    for (root, tag) in &roots {
        for (k, phase) in critical.iter().enumerate() {
            // λ_Δ: 25 for the cable pickup specialist π_1, 0 elsewhere (paper §V).
            let lambda_delta = if args.task == Task::CableInsertion && k == 0 { 25.0 } else { 0.0 };
            let mut a = specialist_args(
                args,
                prof,
                proto,
                root,
                phase,
                false,
                lambda_delta,
                stage_seed(seed, 4 + k as u64),
            );
            // The cable generalist reaches the fixture in few full episodes (7 % in the default run), which would
            // leave π_2 about 310 owned steps in 200 episodes: it practises from the standardized insertion entry instead.
            if args.task == Task::CableInsertion && phase == "insertion" {
                a.entry_state = Some(phase.clone());
            }
            if args.task == Task::CableInsertion && k == 0 {
                a.owned_step_limit = Some(CABLE_PICKUP_OWNED_STEP_LIMIT);
                // π₁'s exit pays only once the generalist has carried the connector to the fixture, and validation
                // scores that: paid on the pickup exit alone, π₁ picked more than the generalist but reached the
                // fixture less (28.3 and 51.7 % from its handovers on seeds 1 and 2, against 63.3 and 65.0 %);
                // carried, 68.3 / 70.0 / 70.0 % (BENCHMARKS §4, "π₁ paid for the carry").
                a.exit_carried = true;
            }
            a.offline_demos = (prof.specialist_demo_episodes > 0).then(|| demos.clone());
            st.run(&format!("{tag}specialist-{phase}"), &a, |_| specialist::run(&a))?;
        }
        if tag.is_empty() && with_full {
            // The paper's "same interaction and update budgets": the same online episodes, and the online update
            // total the first phase specialist made (at UTD 5 per owned transition the ablation, owning every
            // step, would make ~15× more).
            let phase_train = RunDir::new(root).specialist_train(&critical[0]);
            let total = routerlt_learn::specialist::training::read_summary(&phase_train)
                .with_context(|| {
                    format!("the update budget of the full-trajectory ablation ({})", phase_train.display())
                })?
                .online_updates;
            let mut a = specialist_args(args, prof, proto, root, &critical[0], true, 0.0, stage_seed(seed, 9));
            a.update_budget = Some(total);
            a.offline_demos = (prof.specialist_demo_episodes > 0).then(|| demos.clone());
            st.run("specialist-full-trajectory", &a, |_| specialist::run(&a))?;
        }
        routing_and_router(st, root, tag, args.task, prof, proto, seed)?;
    }
    Ok(())
}

/// Stage 4 under `root` (stage names prefixed by `tag`): routing labels under privileged routing with the frozen
/// specialists, then f_φ and the η grid search. When the labels hold no decision of the critical phase, the router
/// folder records why (`unavailable.json`) and the learned-router rows are reported as not evaluated.
pub fn routing_and_router(
    st: &mut StageRunner,
    root: &Path,
    tag: &str,
    task: Task,
    prof: &Profile,
    proto: &Protocol,
    seed: u64,
) -> anyhow::Result<()> {
    let c = RoutingStage {
        run: root.to_path_buf(),
        episodes: prof.routing_episodes,
        env: task,
        task: training_items(task, prof),
        seed: stage_seed(seed, 10),
        val_fraction: 0.25,
        delta_r: proto.delta_r,
        c_vla: proto.c_vla,
        c_spec: proto.c_spec,
        self_route: false,
        image_size: prof.image_size,
        entry_state: (prof.routing_entry_every > 0).then(|| "pickup".to_string()),
        entry_every: prof.routing_entry_every,
    };
    let key = stage_config(&c)?;
    st.run(&format!("{tag}routing"), &key, |_| collect::routing(&c))?;
    let r = RouterStage {
        // The stage runner hands each stage a fresh folder of its own.
        force: true,
        run: root.to_path_buf(),
        dataset: None,
        window: proto.window,
        stride_seconds: 0.5,
        delta_r: Some(proto.delta_r),
        epochs: prof.router_epochs,
        batch_size: 256,
        lr: 1e-3,
        patience: 15,
        seed: stage_seed(seed, 11),
        grid: None,
        recall_floor: 1.0,
        false_entry_ceiling: 0.1,
        tolerance: proto.tolerance,
        relabel_rounds: 0,
        relabel_episodes: None,
        task: Vec::new(),
        image_size: None,
    };
    // The relabelled router (ours, beyond the paper) for the main representation only: the same fit, then
    // `relabel_rounds` rounds of labels from its own deployed rollouts, into `router-relabel/`.
    let relabel = (prof.relabel_rounds > 0 && tag.is_empty()).then(|| RouterStage {
        relabel_rounds: prof.relabel_rounds,
        relabel_episodes: (prof.relabel_episodes > 0).then_some(prof.relabel_episodes),
        task: training_items(task, prof),
        image_size: Some(prof.image_size),
        tolerance: prof.relabel_tolerance,
        ..r.clone()
    });
    router_stage(st, &format!("{tag}router"), r)?;
    if let Some(a) = relabel {
        router_stage(st, &format!("{tag}router-relabel"), a)?;
    }
    Ok(())
}

/// One router stage; when the routing labels hold no decision of the critical phase (the generalist never
/// reached it under privileged routing) there is nothing to fit, and the folder records why.
fn router_stage(st: &mut StageRunner, name: &str, r: RouterStage) -> anyhow::Result<()> {
    let key = stage_config(&r)?;
    st.run(name, &key, |dir| match router::run(&r) {
        Err(e)
            if matches!(
                e.downcast_ref::<routerlt_learn::router::RouterError>(),
                Some(routerlt_learn::router::RouterError::NoDecisionLabelled { .. })
            ) =>
        {
            let why = serde_json::json!({ "reason": format!("{e:#}") });
            println!("router not trained: {e:#}");
            routerlt_data::atomic::write_atomic(dir.join(UNAVAILABLE), why.to_string().as_bytes())?;
            Ok(())
        }
        other => other,
    })?;
    Ok(())
}

/// A stage's typed, path-free configuration as JSON (its key; `#[serde(skip)]` keeps paths and switches that do
/// not change the artifact out, so a moved run directory or a relative path is still cached).
fn stage_config<T: Serialize>(args: &T) -> anyhow::Result<serde_json::Value> {
    Ok(serde_json::to_value(args)?)
}

/// A relative symlink `at → target`, created once.
fn link(at: &Path, target: &Path) -> anyhow::Result<()> {
    if std::fs::symlink_metadata(at).is_ok() {
        return Ok(());
    }
    std::os::unix::fs::symlink(target, at)
        .with_context(|| format!("linking {} → {}", at.display(), target.display()))
}

/// T_own of the cable pickup specialist π_1's training episodes. Its phase exits within 12–34 owned steps in
/// most successful episodes (a regrasp occasionally takes up to ≈ 200); a failed grasp otherwise leaves π_1 owning
/// the ≈ 280 steps to the time limit, pressing the arm into the table away from the connector, and each such
/// episode cost ≈ 705 updates (a 200-episode stage of over 3 h). At 60 the 200-episode stage of training seed 0
/// took 486 s and deployed a point validating 17 of 20 against its offline fit's 15 (BENCHMARKS §4, "π₁ from the
/// generalist's own pickup handovers").
pub const CABLE_PICKUP_OWNED_STEP_LIMIT: u32 = 60;

#[allow(clippy::too_many_arguments)]
fn specialist_args(
    args: &ReproduceStage,
    prof: &Profile,
    proto: &Protocol,
    root: &Path,
    phase: &str,
    full_trajectory: bool,
    lambda_delta: f32,
    seed: u64,
) -> SpecialistStage {
    SpecialistStage {
        task: args.task,
        phase: phase.to_string(),
        run: root.to_path_buf(),
        episodes: prof.specialist_episodes as u32,
        warmup_episodes: (prof.specialist_episodes as u32 / 10).max(1),
        offline_updates: prof.specialist_offline_updates,
        utd: 5.0,
        update_budget: None,
        min_buffer: 256,
        online_mix_min: 0,
        owned_step_limit: None,
        eval_every: prof.specialist_eval_every,
        eval_episodes: prof.specialist_eval_episodes,
        offline_fraction: 0.5,
        chunk: Some(proto.c_spec),
        anchor_stride: 2,
        c_vla: Some(proto.c_vla),
        delta_r: Some(proto.delta_r),
        hidden: prof.specialist_hidden,
        batch: prof.specialist_batch,
        checkpoint_every: 1_000,
        full_trajectory,
        lambda_delta,
        lambda_q_scale: 1.0,
        action_std: None,
        ref_dropout: None,
        exit_grasp_tolerance_mm: None,
        exit_carried: false,
        entry_state: None,
        entry_state_fraction: None,
        item: training_items(args.task, prof),
        // The caller points this at the seed's demonstrations (the image-only sibling run has none of its own).
        offline_demos: None,
        offline_demo_episodes: prof.specialist_demo_episodes,
        residual_bound: None,
        lambda_delta_dims: Vec::new(),
        q_normalize: false,
        actor_offline_only: false,
        select_candidates: 0,
        action_std_dims: Vec::new(),
        lambda_ref_weights: Vec::new(),
        target_clip: Vec::new(),
        privileged_pose: false,
        resume: false,
        force: true,
        seed,
    }
}

/// The items every training stage of `task` takes in turn (empty: the env's choice per seed).
fn training_items(task: Task, prof: &Profile) -> Vec<String> {
    if task == Task::PickPlace && prof.train_on_eval_items {
        PICK_PLACE_EVAL_ITEMS.iter().map(|s| s.to_string()).collect()
    } else {
        Vec::new()
    }
}

/// The `routerlt demos` arguments of stage 0 for a profile.
fn demo_args(task: Task, prof: &Profile, noise: f32, seed: u64, out: &Path) -> DemosStage {
    DemosStage {
        task,
        episodes: prof.demo_episodes as u32,
        noise,
        seed,
        out: out.to_path_buf(),
        image_size: prof.image_size,
        successes_only: true,
        force: true,
        item: training_items(task, prof),
        protocol: None,
        quiet: false,
        dart: prof.dart,
    }
}

/// Scripted expert demonstrations into a LeRobotDataset v3.0 folder (stage 0).
fn collect_demos(a: &DemosStage) -> anyhow::Result<()> {
    let c = demos::collect(a)?;
    if c.successes == 0 {
        anyhow::bail!("no successful demonstration among {} episodes (noise {})", c.run, a.noise);
    }
    Ok(())
}

/// Figures of one protocol; a figure that cannot be drawn is reported in the markdown, not fatal.
fn write_figures(md: &mut String, per: &Report, run: &Path, tag: &str, protocol: Option<&str>) {
    use crate::pipeline::figures;
    let fig = run.join("figures");
    if let Err(e) = std::fs::create_dir_all(&fig) {
        let _ = writeln!(md, "\n(figures not written: {e})\n");
        return;
    }
    let mut items: Vec<(String, anyhow::Result<Vec<PathBuf>>)> = vec![(
        "Stage survival (Wilson 95 % whiskers)".into(),
        figures::survival(per, &fig.join(format!("survival{tag}")), &format!("{} stage survival{tag}", per.task)),
    )];
    // The lowest seed with results (a `--only-seed 2` run has no seed 0).
    let first = per.methods.iter().map(|m| m.seed).min().unwrap_or(0);
    if let Some(seed) = per.methods.iter().filter(|m| m.method == "routerlt").map(|m| m.seed).min() {
        items.push((
            format!("Controller ownership of a representative RouteRLT episode, seed {seed} (frames at each switch in the PNG)"),
            figures::timeline(
                per,
                &run.join(format!("seed{seed}")),
                Method::RouterLt,
                seed,
                protocol,
                &fig.join(format!("timeline{tag}")),
            ),
        ));
    }
    if tag.is_empty() || tag == "-operator-aligned" {
        items.push((
            format!("Learning curves (seed {first})"),
            figures::learning_curves(&run.join(format!("seed{first}")), &fig.join("curves")),
        ));
    }
    for (caption, res) in items {
        match res {
            Ok(files) => {
                let _ = writeln!(md, "\n**{caption}**\n");
                for f in files.iter().filter(|f| f.extension().is_some_and(|e| e == "png")) {
                    let rel = f.strip_prefix(run).unwrap_or(f);
                    let _ = writeln!(md, "![{caption}]({})", rel.display());
                }
            }
            Err(e) => {
                let _ = writeln!(md, "\n({caption}: not drawn: {e:#})");
            }
        }
    }
}

/// Each method's routing analysis pooled over the training seeds of `per` (the embedded benchmark's entries), from
/// every seed's trace (`RUN/seed<S>/traces/`, [`eval::trace_name`]); a method whose traces are missing or do not
/// reproduce their entries is listed with the reason instead.
fn pool_over_seeds(
    run: &Path,
    per: &Report,
    protocol: Option<&str>,
) -> (Vec<report::PooledRouting>, Vec<(String, String)>) {
    let (mut pooled, mut not_pooled) = (Vec::new(), Vec::new());
    for method in report::method_names(&per.methods) {
        let entries: Vec<&report::MethodReport> =
            per.methods.iter().filter(|m| m.method == method && !m.routing.is_empty()).collect();
        if entries.is_empty() {
            continue;
        }
        let read = entries
            .iter()
            .map(|e| {
                let critical: Vec<String> = e.routing.iter().map(|r| r.phase.clone()).collect();
                let name = eval::trace_name(&e.method, protocol, e.seed, &e.env, &per.task);
                let path = run.join(format!("seed{}", e.seed)).join("traces").join(name);
                Ok((*e, crate::pipeline::evaluate::routing_episodes_from_trace(&path, &critical)?))
            })
            .collect::<anyhow::Result<Vec<_>>>();
        match read.and_then(|entries| report::pool_routing(&entries)) {
            Ok(p) => pooled.push(p),
            Err(e) => not_pooled.push((method, format!("{e:#}"))),
        }
    }
    (pooled, not_pooled)
}

/// One protocol's tables; `pooled` is the routing analysis pooled over seeds, placed after the per-seed one (a
/// report of several seeds).
fn write_markdown_section(
    md: &mut String,
    per: &Report,
    protocol: Option<&str>,
    cable: bool,
    pooled: Option<&str>,
) {
    let _ = writeln!(md, "## {}\n", protocol.map_or("Main results".to_string(), |p| format!("Protocol: {p}")));
    if cable {
        let seeds = report::seed_count(&per.methods);
        if seeds > 1 {
            md.push_str(&report::cable_over_seeds_markdown(&per.methods));
            let _ = writeln!(md, "\nPer seed, with Wilson 95 % intervals:\n");
        }
        md.push_str(&report::cable_markdown(&per.methods));
        if !per.isolated.is_empty() {
            let _ = writeln!(
                md,
                "\n### Isolated evaluations (router bypassed)\n\n`<method>-entry-<phase>`: from VLA@10's own rollouts on \
                 entry seeds (6·10¹¹ + i, until 60 of them entered the phase), each replayed to the step it entered \
                 the phase and handed over live: the states the generalist itself hands over. \
                 `<method>-entry-insertion-standardized`: from the env's standardized insertion entry, the scripted \
                 expert's grasp at the operator-aligned pre-insertion pose.\n"
            );
            if seeds > 1 {
                md.push_str(&report::cable_over_seeds_markdown(&per.isolated));
                let _ = writeln!(md, "\nPer seed, with Wilson 95 % intervals:\n");
            }
            md.push_str(&report::cable_markdown(&per.isolated));
            let _ = writeln!(
                md,
                "\nPaper (real robot): π1 83.3 % vs SmolVLA@10 0.0 % on pickup; π2 62.1 % vs 8.0 % on insertion."
            );
        }
    } else {
        md.push_str(&report::table2_markdown(&per.methods));
        if !per.isolated.is_empty() {
            let _ = writeln!(
                md,
                "\n### Isolated pickup (from VLA@10's own phase entries on entry seeds, router bypassed)\n"
            );
            md.push_str(&report::isolated_pick_place_markdown(&per.isolated));
        }
    }
    let _ = writeln!(md, "\n### The paper's claims on this run\n");
    md.push_str(&report::claims_markdown(&per.methods, cable));
    let _ = writeln!(md, "\n### Where failures happen\n");
    md.push_str(&report::failures_markdown(&per.methods));
    for sk in &per.skipped {
        let _ = writeln!(md, "\n**Not evaluated: {} (seed {})** — {}", sk.method, sk.seed, sk.reason);
    }
    let _ = writeln!(md, "\n### Routing analysis\n");
    md.push_str(&report::routing_markdown(&per.methods));
    if let Some(pooled) = pooled {
        md.push_str(pooled);
    }
    let _ = writeln!(md, "\n### Faults (clamped actions apart from real faults)\n");
    md.push_str(&report::faults_markdown(&per.methods));
    let checked: u64 = per.methods.iter().chain(&per.isolated).map(|m| m.provenance.episodes_checked).sum();
    let violations: u64 = per.methods.iter().chain(&per.isolated).map(|m| m.provenance.violations).sum();
    let _ = writeln!(md, "\nProvenance audit: {checked} episodes checked, {violations} violations.\n");
}

/// Which actor each seed's specialists deployed (`selection.json`: the best validation point) and their realized
/// budgets (`summary.json`).
fn specialists_markdown(run: &Path, seeds: u64) -> String {
    use routerlt_learn::specialist::training::{Selection, read_summary};
    let mut md = String::from(
        "\n## Specialists\n\nDeployed actor = the best of the validation points (deterministic mean, training-validation \
         seeds; ties go to the later).\n\n| seed | specialist | online episodes | online updates (realized UTD) | \
         validation points (successes/episodes @ online episode) | deployed |\n|---|---|---|---|---|---|\n",
    );
    let roots = (0..seeds).flat_map(|seed| {
        let sd = run.join(format!("seed{seed}"));
        [(seed, sd.clone(), ""), (seed, RunDir::new(&sd).image_only().root().to_path_buf(), "image-only/")]
    });
    for (seed, sd, tag) in roots {
        let Ok(entries) = std::fs::read_dir(&sd) else { continue };
        let mut names: Vec<String> = entries
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .filter(|n| n.starts_with("specialist-") && !n.ends_with(".train"))
            .collect();
        names.sort();
        for name in names {
            let sel: Option<Selection> = std::fs::read_to_string(sd.join(&name).join("selection.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok());
            let Ok(sum) = read_summary(&sd.join(format!("{name}.train"))) else { continue };
            let points = sel.as_ref().map_or("–".into(), |s| {
                s.points
                    .iter()
                    .map(|p| format!("{}/{} @{}", p.successes, p.episodes, p.online_episodes))
                    .collect::<Vec<_>>()
                    .join(", ")
            });
            let chosen = sel
                .and_then(|s| s.chosen)
                .map_or("final actor".into(), |c| format!("@{} ({} updates)", c.online_episodes, c.updates));
            let _ = writeln!(
                md,
                "| {seed} | {tag}{} | {} | {} ({:.2}) | {points} | {chosen} |",
                name.trim_start_matches("specialist-"),
                sum.episodes,
                sum.online_updates,
                sum.realized_utd
            );
        }
    }
    md
}

/// Per seed and router: the chosen η and whether it met the grid's constraints; when none did, which constraint
/// was relaxed and by how much (the chosen η's value against the bound), from `router/metrics.json`.
fn stabilizer_markdown(run: &Path, seeds: u64) -> String {
    let mut md = String::from(
        "\n## Stabilizer η (grid search on validation episodes)\n\n| seed | router | η (τ_enter, τ_exit, d_enter, d_exit, \
         d_occ) | feasible grid points | entry recall (floor) | false entries / episode (ceiling) | relaxed |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for seed in 0..seeds {
        let sd = run.join(format!("seed{seed}"));
        for (tag, dir) in [
            ("routerlt", RunDir::new(&sd).router()),
            ("routerlt-relabel", RunDir::new(&sd).router_relabel()),
            ("routerlt-image-only", RunDir::new(&sd).image_only().router()),
        ] {
            let path = dir.join("metrics.json");
            let Ok(text) = std::fs::read_to_string(&path) else { continue };
            let Ok(m) = serde_json::from_str::<serde_json::Value>(&text) else {
                let _ = writeln!(md, "| {seed} | {tag} | unreadable {} | | | | |", path.display());
                continue;
            };
            let e = &m["eta"];
            let eta = format!(
                "{:.2}, {:.2}, {}, {}, {}",
                e["tau_enter"].as_f64().unwrap_or(f64::NAN),
                e["tau_exit"].as_f64().unwrap_or(f64::NAN),
                e["d_enter"],
                e["d_exit"],
                e["d_occ"]
            );
            let g = &m["grid"];
            let c = &g["constraints"];
            let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
            let (recall, floor) = (num(&m["entry_recall"]), num(&c["entry_recall_floor"]));
            let (fe, ceil) = (num(&m["false_entries_per_episode"]), num(&c["false_entries_ceiling"]));
            let relaxed = match g["relaxation"].as_str() {
                None => "none".to_string(),
                Some(r) => r
                    .split(',')
                    .map(|k| match k {
                        "entry_recall_floor" => format!("entry recall floor: {recall:.2} < {floor:.2}"),
                        "false_entries_ceiling" => format!("false-entry ceiling: {fe:.2} > {ceil:.2}"),
                        other => other.to_string(),
                    })
                    .collect::<Vec<_>>()
                    .join("; "),
            };
            let _ = writeln!(
                md,
                "| {seed} | {tag} | {eta} | {} of {} | {} ({floor:.2}) | {} ({ceil:.2}) | {relaxed} |",
                g["feasible_count"],
                g["size"],
                cell(recall, 2),
                cell(fe, 2)
            );
        }
    }
    md
}

/// Per seed and relabel round of `routerlt-relabel`: how the deployed router of the previous round routed that
/// round's rollouts (strict, against their privileged labels), then the refit's validation numbers on every
/// validation episode and on the privileged ones alone (`router-relabel/metrics.json`, `…/routing/meta.json`).
fn relabel_markdown(run: &Path, seeds: u64) -> String {
    use routerlt_learn::router::{RelabelRollouts, RoundMetrics};
    let mut md = String::from(
        "\n## Relabel rounds (routerlt-relabel: labels from the deployed router's own rollouts)\n\nRound 0 is the fit on \
         the privileged labels (the `routerlt` router); round R adds R's rollouts of the deployed RouteRLT on relabel \
         seeds (7·10¹¹ on). Deployed: that round's rollouts, strict (k = 0). Validation: η* on every validation \
         episode / on the privileged validation episodes alone.\n\n| seed | round | rollouts (successes) | deployed: \
         false entries / episode | deployed: entry recall | val AUPRC | η | val: false entries / episode | val: entry \
         recall | privileged val: false entries / episode | privileged val: entry recall |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut any = false;
    for seed in 0..seeds {
        let dir = RunDir::new(run.join(format!("seed{seed}"))).router_relabel();
        let Ok(text) = std::fs::read_to_string(dir.join("metrics.json")) else { continue };
        let rounds: Option<Vec<RoundMetrics>> = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|m| serde_json::from_value(m.get("rounds")?.clone()).ok());
        let Some(rounds) = rounds else {
            let _ =
                writeln!(md, "| {seed} | unreadable {} | | | | | | | | | |", dir.join("metrics.json").display());
            continue;
        };
        let rollouts: Vec<RelabelRollouts> = std::fs::read_to_string(dir.join("routing").join("meta.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|m| serde_json::from_value(m.get("relabel")?.clone()).ok())
            .unwrap_or_default();
        for r in rounds {
            any = true;
            let d = rollouts.iter().find(|x| x.round == r.round);
            let (n, dfe, drec) = match d {
                Some(d) => (
                    format!("{} ({})", d.seeds.len(), d.successes),
                    cell(d.deployed.strict.false_entries_per_episode, 2),
                    cell(d.deployed.strict.entry_recall.unwrap_or(f64::NAN), 3),
                ),
                None => ("privileged set".into(), "–".into(), "–".into()),
            };
            let e = r.eta;
            let _ = writeln!(
                md,
                "| {seed} | {} | {n} | {dfe} | {drec} | {:.4} | {:.2}, {:.2}, {}, {}, {} | {} | {} | {} | {} |",
                r.round,
                r.val_auprc,
                e.tau_enter,
                e.tau_exit,
                e.d_enter,
                e.d_exit,
                e.d_occ,
                cell(r.val.false_entries_per_episode, 2),
                cell(r.val.entry_recall, 3),
                cell(r.privileged_val.false_entries_per_episode, 2),
                cell(r.privileged_val.entry_recall, 3)
            );
        }
    }
    if any { md } else { String::new() }
}

/// A table cell: `–` where the value is undefined (e.g. entry recall without any target interval).
fn cell(v: f64, digits: usize) -> String {
    if v.is_finite() { format!("{v:.digits$}") } else { "–".into() }
}

/// Print a terminal summary of the main methods (all methods when `only` is empty).
pub fn print_summary(report: &Report, only: &[&str]) {
    println!(
        "\n{:<28} {:>7} {:>9} {:>9} {:>9} {:>8} {:>10}",
        "method", "seeds", "success%", "pickup%", "per-1k", "recall", "switch/ep"
    );
    let mut names: Vec<&str> = Vec::new();
    for m in &report.methods {
        if !names.contains(&m.method.as_str()) && (only.is_empty() || only.iter().any(|o| m.method.starts_with(o)))
        {
            names.push(&m.method);
        }
    }
    for name in names {
        let rows: Vec<_> = report.methods.iter().filter(|m| m.method == name).collect();
        let avg = |f: &dyn Fn(&report::MethodReport) -> Option<f64>| {
            let v: Vec<f64> = rows.iter().filter_map(|r| f(r)).collect();
            if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
        };
        println!(
            "{:<28} {:>7} {:>9} {:>9} {:>9} {:>8} {:>10}",
            name,
            rows.len(),
            cell(100.0 * avg(&|r| r.rates.get("success").copied()), 1),
            cell(100.0 * avg(&|r| r.rates.get("pickup").copied()), 1),
            cell(avg(&|r| r.rates.get("successes_per_1000").copied()), 2),
            cell(avg(&|r| r.routing.first().and_then(|x| x.near_boundary.entry_recall)), 3),
            cell(avg(&|r| Some(r.switches_per_episode)), 2),
        );
    }
    for sk in &report.skipped {
        println!("{:<28} not evaluated (seed {}): {}", sk.method, sk.seed, sk.reason);
    }
    let checked: u64 = report.methods.iter().map(|m| m.provenance.episodes_checked).sum();
    let bad: u64 = report.methods.iter().map(|m| m.provenance.violations).sum();
    println!("provenance audit: {checked} episodes checked, {bad} violations");
}

/// Run the command.
pub fn run(args: &ReproduceStage) -> anyhow::Result<()> {
    let out = reproduce(args)?;
    print_summary(&out.report, &[]);
    println!("report: {}", out.run.join("report.md").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::stages::StageRunner;

    #[test]
    fn the_report_says_per_seed_whether_eta_was_feasible_and_how_far_a_relaxed_constraint_was_missed() {
        let tmp = tempfile::tempdir().unwrap();
        let metrics = |recall: f64, fe: f64, relaxation: serde_json::Value, count: u64| {
            serde_json::json!({
                "eta": {"tau_enter": 0.6, "tau_exit": 0.4, "d_enter": 2, "d_exit": 3, "d_occ": 5},
                "entry_recall": recall,
                "false_entries_per_episode": fe,
                "grid": {"size": 96, "feasible": count > 0, "feasible_count": count, "relaxation": relaxation,
                         "constraints": {"entry_recall_floor": 1.0, "false_entries_ceiling": 0.1, "tolerance": 2}},
            })
        };
        for (seed, m) in [
            (0, metrics(1.0, 0.05, serde_json::Value::Null, 7)),
            (1, metrics(1.0, 0.35, "false_entries_ceiling".into(), 0)),
        ] {
            let d = tmp.path().join(format!("seed{seed}")).join("router");
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("metrics.json"), m.to_string()).unwrap();
        }
        let md = stabilizer_markdown(tmp.path(), 3);
        assert!(
            md.contains("| 0 | routerlt | 0.60, 0.40, 2, 3, 5 | 7 of 96 | 1.00 (1.00) | 0.05 (0.10) | none |"),
            "{md}"
        );
        assert!(md.contains("| 1 | routerlt |") && md.contains("0 of 96"), "{md}");
        assert!(md.contains("false-entry ceiling: 0.35 > 0.10"), "{md}");
        assert!(!md.contains("| 2 |"), "a seed without a router has no row: {md}");
    }

    /// Every stage's key from its typed configuration, with `root` as the run directory.
    fn keys(root: &Path) -> Vec<String> {
        profile_keys(root, "tiny")
    }

    /// Every stage's key under the profile `spec` (a name or a file), with `root` as the run directory.
    fn profile_keys(root: &Path, spec: &str) -> Vec<String> {
        let prof = Profile::resolve(spec).unwrap();
        let args = ReproduceStage {
            task: Task::PickPlace,
            seeds: 1,
            profile: spec.into(),
            run: Some(root.to_path_buf()),
            episodes: None,
            protocol: vec![],
            only_seed: None,
            grad_shards: None,
            no_ablations: false,
        };
        let proto = Protocol::for_task(Task::PickPlace, 20.0);
        let demos = demo_args(Task::PickPlace, &prof, 0.1, 3, &root.join("demos"));
        let spec = specialist_args(&args, &prof, &proto, root, "pickup", false, 0.0, 4);
        let router = RouterStage {
            // The stage runner hands each stage a fresh folder of its own.
            force: true,
            run: root.to_path_buf(),
            dataset: Some(root.join("routing")),
            window: 2,
            stride_seconds: 0.5,
            delta_r: Some(1),
            epochs: 3,
            batch_size: 256,
            lr: 1e-3,
            patience: 15,
            seed: 1,
            grid: None,
            recall_floor: 1.0,
            false_entry_ceiling: 0.1,
            tolerance: 2,
            relabel_rounds: 0,
            relabel_episodes: None,
            task: Vec::new(),
            image_size: None,
        };
        // Unused relabel options stay out of the key, so routers fitted before they existed stay cached.
        let key = stage_config(&router).unwrap();
        assert!(key.get("relabel_rounds").is_none() && key.get("image_size").is_none(), "{key}");
        vec![
            crate::pipeline::stages::config_hash(&stage_config(&demos).unwrap()).unwrap(),
            crate::pipeline::stages::config_hash(&stage_config(&spec).unwrap()).unwrap(),
            crate::pipeline::stages::config_hash(&stage_config(&router).unwrap()).unwrap(),
        ]
    }

    #[test]
    fn stage_keys_hold_no_paths_so_a_moved_or_relative_run_directory_stays_cached() {
        let abs = keys(Path::new("/tmp/somewhere/run"));
        assert_eq!(abs, keys(Path::new("runs/elsewhere")), "relative vs absolute");
        assert_eq!(abs, keys(Path::new("/other/place")), "moved");
        // And the runner itself: a stage completed in one folder is cached after the folder moves.
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        let cfg = stage_config(&demo_args(Task::PickPlace, &Profile::named("tiny").unwrap(), 0.1, 3, &a)).unwrap();
        let mut st = StageRunner::new(&a).unwrap();
        assert!(st.run("demos", &cfg, |_| Ok(())).unwrap());
        std::fs::rename(&a, &b).unwrap();
        let moved =
            stage_config(&demo_args(Task::PickPlace, &Profile::named("tiny").unwrap(), 0.1, 3, &b)).unwrap();
        let mut st = StageRunner::new(&b).unwrap();
        assert!(!st.run("demos", &moved, |_| panic!("a moved, completed stage must not run again")).unwrap());
    }

    #[test]
    fn a_profile_file_gives_the_stage_keys_of_the_named_profile_it_copies() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("tiny-copy.json");
        std::fs::write(&file, Profile::named("tiny").unwrap().to_json()).unwrap();
        let root = Path::new("/tmp/somewhere/run");
        assert_eq!(profile_keys(root, file.to_str().unwrap()), keys(root));
        // The keys depend on the budgets, not on where they were read from: an edited budget changes them.
        let edited = Profile { name: "tiny-wide".into(), specialist_hidden: 64, ..Profile::named("tiny").unwrap() };
        std::fs::write(&file, edited.to_json()).unwrap();
        assert_ne!(profile_keys(root, file.to_str().unwrap()), keys(root));
    }

    #[test]
    fn a_bad_profile_file_is_a_usage_error_naming_the_file_and_the_field_before_anything_is_written() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("bad.json");
        let mut v = serde_json::to_value(Profile::named("tiny").unwrap()).unwrap();
        v["grad_shards"] = 0.into();
        std::fs::write(&file, v.to_string()).unwrap();
        let run = tmp.path().join("run");
        let args = ReproduceStage {
            task: Task::PickPlace,
            seeds: 1,
            profile: file.to_str().unwrap().into(),
            run: Some(run.clone()),
            episodes: None,
            protocol: vec![],
            only_seed: None,
            grad_shards: None,
            no_ablations: false,
        };
        let e = reproduce(&args).err().unwrap();
        assert!(e.downcast_ref::<crate::UsageError>().is_some(), "{e:#}");
        let msg = e.to_string();
        assert!(msg.contains(file.to_str().unwrap()) && msg.contains("grad_shards: 0 is not in 1..=32"), "{msg}");
        assert!(!run.exists(), "a refused profile leaves no run directory");
    }

    #[test]
    fn a_training_argument_changes_the_specialist_key() {
        let prof = Profile::named("tiny").unwrap();
        let proto = Protocol::for_task(Task::PickPlace, 20.0);
        let args = ReproduceStage {
            task: Task::PickPlace,
            seeds: 1,
            profile: "tiny".into(),
            run: None,
            episodes: None,
            protocol: vec![],
            only_seed: None,
            grad_shards: None,
            no_ablations: false,
        };
        let a = specialist_args(&args, &prof, &proto, Path::new("r"), "pickup", false, 0.0, 4);
        let mut b = a.clone();
        b.utd = 2.0;
        assert_ne!(stage_config(&a).unwrap(), stage_config(&b).unwrap());
    }
}
