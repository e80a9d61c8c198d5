//! Measure the generalist on the embedded benchmark (issue 5, the premise): VLA@K rollouts on held-out seeds.
//!
//! ```text
//! # collect demos in memory with the scripted expert, train, save, evaluate
//! cargo run --release -p routerlt-learn --example eval_vla -- --task pick-place --demos 100 --noise 0.1 \
//!     --train-steps 3000 --save RUN/vla --episodes 60 --k 5,10
//! # evaluate an existing checkpoint
//! cargo run --release -p routerlt-learn --example eval_vla -- --task pick-place --vla RUN/vla --episodes 60 --k 10
//! ```
//!
//! `--encoder-steps N [--image-only true] [--save-encoder DIR]` then trains the RL-token encoder on the frozen
//! generalist and prints its held-out reconstruction MSE next to the mean-token predictor's.
//!
//! Prints full-task success, stage success (pickup; fixture arrival / insertion for cable-insertion), successes
//! per 1,000 steps, and the histogram of the privileged phase each failed episode ended in. Demo seeds are
//! `0..demos`; evaluation seeds are `1_000_000 + i` (held out, the same order for every K).

use routerlt_core::{ResetOptions, StageFlags};
use routerlt_learn::encoder::{EncoderConfig, EncoderTrainConfig, FrozenEncoder, prefix_cache, train_encoder};
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{
    ActionHead, DemoEpisode, DemoFrame, DemoSet, Profile, StemActivation, Vla, VlaTrainConfig, config_for,
    dagger_rollout, frames_of, profile_sizes, train_vla, train_vla_from,
};
use routerlt_sim::{SimConfig, make_env};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

struct Opts {
    task: String,
    vla: Option<PathBuf>,
    save: Option<PathBuf>,
    demos: usize,
    noise: f32,
    train_steps: usize,
    batch: usize,
    grad_shards: usize,
    head: ActionHead,
    profile: Profile,
    episodes: usize,
    ks: Vec<usize>,
    seed: u64,
    encoder_steps: usize,
    image_only: bool,
    save_encoder: Option<PathBuf>,
    eval_seed_base: u64,
    debug: bool,
    lr: f64,
    dart: bool,
    priv_state: bool,
    /// Pick-place items the demonstrations and the evaluation cycle through (empty: the env's choice per seed).
    tasks: Vec<String>,
    /// Actions per action-expert query.
    apq: usize,
    /// (S, p) overriding the profile's.
    image: Option<(usize, usize)>,
    /// Keypoint stem (hidden width, activation) overriding the default.
    kp: Option<(usize, StemActivation)>,
    /// DAgger: rounds, episodes per round, fine-tuning steps per round.
    dagger: (usize, usize, usize),
}

fn parse() -> Result<Opts, String> {
    let mut o = Opts {
        task: "pick-place".into(),
        vla: None,
        save: None,
        demos: 100,
        noise: 0.1,
        train_steps: 3000,
        batch: 32,
        grad_shards: 1,
        head: ActionHead::Regression,
        profile: Profile::Default,
        episodes: 60,
        ks: vec![5, 10],
        seed: 0,
        encoder_steps: 0,
        image_only: false,
        save_encoder: None,
        eval_seed_base: 1_000_000,
        debug: false,
        lr: 1e-3,
        dart: false,
        priv_state: false,
        apq: 1,
        tasks: Vec::new(),
        image: None,
        kp: None,
        dagger: (0, 100, 3000),
    };
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < args.len() {
        let v = args.get(i + 1).cloned().ok_or_else(|| format!("{} needs a value", args[i]))?;
        let num = |s: &str| s.parse::<usize>().map_err(|e| format!("{}: {e}", args[i]));
        match args[i].as_str() {
            "--task" => o.task = v,
            "--vla" => o.vla = Some(v.into()),
            "--save" => o.save = Some(v.into()),
            "--demos" => o.demos = num(&v)?,
            "--noise" => o.noise = v.parse().map_err(|e| format!("--noise: {e}"))?,
            "--train-steps" => o.train_steps = num(&v)?,
            "--batch" => o.batch = num(&v)?,
            "--grad-shards" => o.grad_shards = num(&v)?,
            "--episodes" => o.episodes = num(&v)?,
            "--seed" => o.seed = v.parse().map_err(|e| format!("--seed: {e}"))?,
            "--head" => {
                o.head = match v.as_str() {
                    "regression" => ActionHead::Regression,
                    "flow" => ActionHead::Flow { steps: 10 },
                    _ => return Err("--head regression|flow".into()),
                }
            }
            "--profile" => {
                o.profile = match v.as_str() {
                    "tiny" => Profile::Tiny,
                    "default" => Profile::Default,
                    _ => return Err("--profile tiny|default".into()),
                }
            }
            "--eval-seed-base" => o.eval_seed_base = v.parse().map_err(|e| format!("--eval-seed-base: {e}"))?,
            "--debug" => o.debug = v == "true",
            "--dart" => o.dart = v == "true",
            "--priv-state" => o.priv_state = v == "true",
            "--dagger-rounds" => o.dagger.0 = num(&v)?,
            "--dagger-episodes" => o.dagger.1 = num(&v)?,
            "--dagger-steps" => o.dagger.2 = num(&v)?,
            "--image" => {
                let (a, b) = v.split_once('/').ok_or("--image S/p")?;
                o.image = Some((num(a)?, num(b)?));
            }
            "--apq" => o.apq = num(&v)?,
            "--kp" => {
                let (h, a) = v.split_once('/').ok_or("--kp H/relu|gelu")?;
                let act = match a {
                    "relu" => StemActivation::Relu,
                    "gelu" => StemActivation::Gelu,
                    _ => return Err("--kp H/relu|gelu".into()),
                };
                o.kp = Some((num(h)?, act));
            }
            "--tasks" => o.tasks = v.split(',').map(|t| t.trim().to_string()).collect(),
            "--lr" => o.lr = v.parse().map_err(|e| format!("--lr: {e}"))?,
            "--encoder-steps" => o.encoder_steps = num(&v)?,
            "--image-only" => o.image_only = v == "true",
            "--save-encoder" => o.save_encoder = Some(v.into()),
            "--k" => o.ks = v.split(',').map(num).collect::<Result<_, _>>()?,
            a => return Err(format!("unknown argument {a}")),
        }
        i += 2;
    }
    if o.priv_state && o.dagger.0 > 0 {
        return Err("--priv-state is a perception diagnostic; DAgger rollouts use the plain q_t".into());
    }
    Ok(o)
}

/// q_t as the policy sees it: with `--priv-state true` (a diagnostic, never a benchmark row) pick-place's target
/// x/y from `info.state` are appended, so perception is bypassed and only control is learned.
fn policy_state(o: &Opts, proprio: &[f32], info: &routerlt_core::StepInfo) -> Vec<f32> {
    let mut q = proprio.to_vec();
    if o.priv_state {
        let x = info.state.as_deref().unwrap_or(&[]);
        q.extend([x.first().copied().unwrap_or(0.0) as f32, x.get(1).copied().unwrap_or(0.0) as f32]);
    }
    q
}

/// Reset options of the i-th demo or evaluation episode: the items of `--tasks` in turn.
fn reset_options(o: &Opts, i: usize) -> ResetOptions {
    ResetOptions {
        task: (!o.tasks.is_empty()).then(|| o.tasks[i % o.tasks.len()].clone()),
        ..ResetOptions::default()
    }
}

fn collect(o: &Opts, image_size: usize) -> Result<DemoSet, String> {
    let cfg = SimConfig { expert_noise: o.noise, ..SimConfig::default() };
    let mut env = make_env(&o.task, &cfg).map_err(|e| e.to_string())?;
    let spec = env.spec().clone();
    let cams: Vec<String> = spec.cameras.iter().map(|c| c.name.clone()).collect();
    let q_dim = spec.proprio_dim + if o.priv_state { 2 } else { 0 };
    let mut set = DemoSet::new(cams.clone(), image_size, q_dim, spec.action_dim);
    let (mut ok, mut tried) = (0, 0);
    let t0 = Instant::now();
    let mut seed = 0u64;
    while ok < o.demos && tried < o.demos * 3 {
        let (mut obs, mut info) = env.reset(seed, &reset_options(o, seed as usize)).map_err(|e| e.to_string())?;
        seed += 1;
        tried += 1;
        let mut frames = Vec::new();
        let mut stages = StageFlags::default();
        loop {
            let (label, a) = if o.dart {
                env.expert_action_pair()
            } else {
                let a = env.expert_action();
                (a.clone(), a)
            };
            let images = frames_of(&obs.images, &cams, image_size).map_err(|e| e.to_string())?;
            frames.push(DemoFrame { images, state: policy_state(o, &obs.proprio, &info), action: label });
            let st = env.step(&a).map_err(|e| e.to_string())?;
            stages = stages.union(st.info.stages);
            obs = st.observation;
            info = st.info;
            if st.terminated || st.truncated {
                break;
            }
        }
        // Demonstrations are the expert's successful episodes (as a teleoperated dataset would be).
        if o.debug && ok < 4 {
            for (c, im) in frames[0].images.iter().enumerate() {
                let m = im.iter().map(|&v| f64::from(v)).sum::<f64>() / im.len() as f64;
                let sd = (im.iter().map(|&v| (f64::from(v) - m).powi(2)).sum::<f64>() / im.len() as f64).sqrt();
                let diff = frames[0].images[c]
                    .iter()
                    .zip(&frames[frames.len() / 2].images[c])
                    .filter(|(a, b)| a != b)
                    .count();
                eprintln!(
                    "demo {ok} `{}` camera {c}: mean {m:.1} sd {sd:.1}, {diff} bytes differ from mid-episode; action[0] {:?}",
                    obs.instruction,
                    &frames[0].action[..3]
                );
            }
        }
        if stages.success {
            set.push(DemoEpisode { task: obs.instruction.clone(), frames }).map_err(|e| e.to_string())?;
            ok += 1;
        }
    }
    eprintln!(
        "demos: {ok}/{tried} expert episodes succeeded (σ = {}), {} frames, {:.1} s",
        o.noise,
        set.num_frames(),
        t0.elapsed().as_secs_f64()
    );
    Ok(set)
}

/// One DAgger round: the generalist drives (VLA@10, on seeds no demo or evaluation uses) and the noise-free
/// expert labels every visited state; every episode joins the training set, failed ones included.
fn collect_dagger(o: &Opts, vla: &Vla, set: &mut DemoSet, round: usize) -> Result<usize, String> {
    let mut env = make_env(&o.task, &SimConfig::default()).map_err(|e| e.to_string())?;
    let (mut added, mut succ) = (0, 0);
    for i in 0..o.dagger.1 {
        let seed = 2_000_000 + (round * 10_000 + i) as u64;
        let r = dagger_rollout(vla, env.as_mut(), |e| e.expert_action(), seed, 200, 10)?;
        succ += usize::from(r.success);
        added += r.episode.frames.len();
        set.push(r.episode).map_err(|e| e.to_string())?;
    }
    eprintln!("dagger round {round}: the generalist succeeded in {succ}/{} of its own rollouts", o.dagger.1);
    Ok(added)
}

fn evaluate(o: &Opts, vla: &Vla, k: usize) -> Result<(), String> {
    let mut env = make_env(&o.task, &SimConfig::default()).map_err(|e| e.to_string())?;
    let spec = env.spec().clone();
    let (h, da) = (vla.cfg.horizon, vla.cfg.action_dim);
    let k = k.clamp(1, h);
    let mut succ = 0;
    let mut picked = 0;
    let mut fixture = 0;
    let mut inserted = 0;
    let mut steps_total = 0u64;
    let mut fail_phase: BTreeMap<String, usize> = BTreeMap::new();
    // (successes, picks, episodes) per instruction: which items the generalist fails on.
    let mut per_task: BTreeMap<String, (usize, usize, usize)> = BTreeMap::new();
    // Closest horizontal TCP–target approach (cm) of each failed episode, from pick-place's `info.state`.
    let mut fail_closest: Vec<f64> = Vec::new();
    let mut prefix_us = 0f64;
    let mut calls = 0u64;
    let t0 = Instant::now();
    for i in 0..o.episodes {
        let (mut obs, mut info) =
            env.reset(o.eval_seed_base + i as u64, &reset_options(o, i)).map_err(|e| e.to_string())?;
        let mut stages = info.stages;
        let mut closest = f64::INFINITY;
        let mut furthest = info.privileged_phase;
        let mut queue: Vec<f32> = Vec::new();
        let mut qi = 0;
        // Where the first close command found the TCP: offset in the item's frame (cm), yaw error mod π/2 (rad),
        // height above the item's centre (cm).
        let mut first_close: Option<[f64; 8]> = None;
        loop {
            if qi * da >= queue.len() {
                let frames =
                    frames_of(&obs.images, &vla.cfg.cameras, vla.cfg.image_size).map_err(|e| e.to_string())?;
                let tc = Instant::now();
                let q = policy_state(o, &obs.proprio, &info);
                let p = vla.prefix_tokens(&vla.prefix_input(&frames, &obs.instruction, &q));
                let chunk = vla.decode(p, o.seed ^ obs.t);
                prefix_us += tc.elapsed().as_secs_f64() * 1e6;
                calls += 1;
                if o.debug && i < 2 && obs.t < 200 {
                    let r = |v: &[f32]| v.iter().map(|x| format!("{x:+.2}")).collect::<Vec<_>>().join(" ");
                    eprintln!(
                        "ep {i} t={:3} phase {:?} tcp [{}] proposal[0] [{}] expert [{}]",
                        obs.t,
                        info.privileged_phase,
                        r(&obs.proprio[..3]),
                        r(&chunk[..da]),
                        r(&env.expert_action())
                    );
                }
                queue = chunk[..k * da].to_vec();
                qi = 0;
            }
            let a = queue[qi * da..(qi + 1) * da].to_vec();
            qi += 1;
            if first_close.is_none()
                && a.get(6).is_some_and(|&g| g > 0.0)
                && let Some(x) = info.state.as_deref().filter(|x| x.len() >= 7)
            {
                let (dx, dy) = (x[4] - x[0], x[5] - x[1]);
                let (c, s) = (x[3].cos(), x[3].sin());
                let palm_yaw = f64::from(obs.proprio.get(5).copied().unwrap_or(0.0));
                let q = std::f64::consts::FRAC_PI_2;
                let dyaw = (palm_yaw - x[3]).rem_euclid(q);
                let dyaw = if dyaw > q / 2.0 { dyaw - q } else { dyaw };
                first_close = Some([
                    100.0 * (c * dx + s * dy),
                    100.0 * (-s * dx + c * dy),
                    dyaw,
                    100.0 * (x[6] - x[2]),
                    100.0 * dx,
                    100.0 * dy,
                    100.0 * x[0],
                    100.0 * x[1],
                ]);
            }
            let st = env.step(&a).map_err(|e| e.to_string())?;
            steps_total += 1;
            stages = stages.union(st.info.stages);
            obs = st.observation;
            info = st.info;
            furthest = furthest.max(info.privileged_phase);
            if let Some(x) = info.state.as_deref().filter(|x| x.len() >= 7) {
                closest = closest.min(((x[0] - x[4]).powi(2) + (x[1] - x[5]).powi(2)).sqrt() * 100.0);
            }
            if st.terminated || st.truncated {
                break;
            }
        }
        succ += usize::from(stages.success);
        picked += usize::from(stages.picked);
        let row = per_task.entry(obs.instruction.clone()).or_default();
        row.0 += usize::from(stages.success);
        row.1 += usize::from(stages.picked);
        row.2 += 1;
        if o.debug && !stages.success {
            let task = obs.instruction.split(" and ").next().unwrap_or("").to_string();
            match first_close {
                Some(f) => eprintln!(
                    "fail ep {i} {task}: first close at offset ({:+.1}, {:+.1}) cm, yaw err {:+.2}, height {:+.1} cm, world offset ({:+.1}, {:+.1}) at item ({:+.1}, {:+.1}); picked {}",
                    f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], stages.picked
                ),
                None => eprintln!("fail ep {i} {task}: never closed"),
            }
        }
        fixture += usize::from(stages.at_fixture);
        inserted += usize::from(stages.inserted);
        if !stages.success {
            // A failure happens in the furthest phase reached (the report's `failures_by_phase`).
            let name =
                furthest.and_then(|p| spec.phase_names.get(p as usize).cloned()).unwrap_or_else(|| "none".into());
            *fail_phase.entry(name).or_default() += 1;
            if closest.is_finite() {
                fail_closest.push(closest);
            }
        }
    }
    if !fail_closest.is_empty() {
        let bins = [(0.0, 1.0), (1.0, 3.0), (3.0, 6.0), (6.0, 10.0), (10.0, f64::INFINITY)];
        let counts: Vec<String> = bins
            .iter()
            .map(|&(a, b)| format!("[{a},{b}) cm: {}", fail_closest.iter().filter(|&&c| c >= a && c < b).count()))
            .collect();
        println!("failed episodes, closest horizontal TCP–target approach: {}", counts.join(", "));
    }
    let rows: Vec<String> = per_task
        .iter()
        .map(|(task, (s, p, n))| format!("{}: {s}/{p}/{n}", task.split(" and ").next().unwrap_or(task)))
        .collect();
    println!("per task (success/picked/episodes): {}", rows.join("; "));
    let n = o.episodes.max(1) as f64;
    println!(
        "vla@{k} {}: success {succ}/{} ({:.1} %), pickup {picked} ({:.1} %), fixture {fixture} ({:.1} %), inserted {inserted} ({:.1} %), successes/1000 steps {:.2}, failure phases {:?}, {:.0} µs/proposal, {:.1} s",
        o.task,
        o.episodes,
        100.0 * succ as f64 / n,
        100.0 * picked as f64 / n,
        100.0 * fixture as f64 / n,
        100.0 * inserted as f64 / n,
        1000.0 * succ as f64 / steps_total.max(1) as f64,
        fail_phase,
        prefix_us / calls.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Stage 2 on fresh expert demos: E_φ on the frozen VLA's prefix, reconstruction vs the mean-token predictor on
/// the last 10 (held-out) episodes.
fn train_rl_token(o: &Opts, vla: &Vla) -> Result<(), String> {
    let mut demos = collect(o, vla.cfg.image_size)?;
    let val = demos.split_tail(10);
    let cfg = EncoderConfig::for_vla(vla, o.image_only, 64);
    let t0 = Instant::now();
    let train = prefix_cache(vla, &cfg, &demos, 8000);
    let val = prefix_cache(vla, &cfg, &val, 2000);
    let cache_s = t0.elapsed().as_secs_f64();
    let tc = EncoderTrainConfig {
        steps: o.encoder_steps,
        batch_size: 64,
        lr: 1e-3,
        seed: o.seed,
        grad_shards: o.grad_shards,
    };
    let t1 = Instant::now();
    let t = train_encoder(cfg, &train, Some(&val), &tc, |_, _| {})?;
    println!(
        "encoder (image_only = {}): held-out reconstruction MSE {:.5} vs mean-token {:.5} (ratio {:.3}); prefix cache {} frames in {cache_s:.1} s, {} steps in {:.1} s",
        o.image_only,
        t.recon_mse,
        t.mean_token_mse,
        t.recon_mse / t.mean_token_mse,
        train.n,
        o.encoder_steps,
        t1.elapsed().as_secs_f64()
    );
    if let Some(dir) = &o.save_encoder {
        FrozenEncoder::new(t.cfg, t.encoder).save(dir).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// RMSE per action dimension of the first proposed action against the demonstrated one, over up to 300 training
/// frames: whether BC fits what the policy executes first (the chunk-averaged loss hides it).
fn first_action_fit(vla: &Vla, demos: &DemoSet) {
    let da = vla.cfg.action_dim;
    let total = demos.num_frames();
    let stride = (total / 300).max(1);
    let mut se = vec![0f64; da];
    let mut n = 0usize;
    for i in (0..total).step_by(stride) {
        let Some((e, t)) = demos.locate(i) else { continue };
        let ep = &demos.episodes[e];
        let f = &ep.frames[t];
        let chunk = vla.decode(vla.prefix_tokens(&vla.prefix_input(&f.images, &ep.task, &f.state)), 0);
        for c in 0..da {
            se[c] += f64::from(chunk[c] - f.action[c]).powi(2);
        }
        n += 1;
    }
    let rmse: Vec<String> = se.iter().map(|s| format!("{:.3}", (s / n.max(1) as f64).sqrt())).collect();
    eprintln!("first-action RMSE per dim on {n} training frames: [{}]", rmse.join(", "));
}

fn main() {
    let o = match parse() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let result = (|| -> Result<(), String> {
        let vla = match &o.vla {
            Some(dir) => Vla::load(dir).map_err(|e| e.to_string())?,
            None => {
                let sizes = profile_sizes(o.profile);
                let (s, p) = o.image.unwrap_or((sizes.0, sizes.1));
                let mut demos = collect(&o, s)?;
                let tok = Tokenizer::build(demos.tasks(), None);
                let mut cfg = config_for(&demos, &tok, o.profile, o.head, 50);
                (cfg.image_size, cfg.patch) = (s, p);
                cfg.actions_per_query = o.apq;
                if let Some((h, a)) = o.kp {
                    (cfg.keypoint_hidden, cfg.keypoint_activation) = (h, a);
                }
                let tc = VlaTrainConfig {
                    steps: o.train_steps,
                    batch_size: o.batch,
                    lr: o.lr,
                    seed: o.seed,
                    grad_shards: o.grad_shards,
                };
                let t0 = Instant::now();
                let every = (o.train_steps / 10).max(1);
                let t = train_vla(cfg, tok, &demos, None, &tc, |s, l| {
                    if s % every == 0 {
                        eprintln!("step {s}: loss {l:.4}");
                    }
                })?;
                eprintln!(
                    "trained in {:.1} s, {:.0} samples/s, final loss {:?}",
                    t0.elapsed().as_secs_f64(),
                    t.samples_per_s,
                    t.curve.last().map(|p| p.train)
                );
                let mut t = t;
                for round in 0..o.dagger.0 {
                    let td = Instant::now();
                    let added = collect_dagger(&o, &t.vla, &mut demos, round)?;
                    let tc2 = VlaTrainConfig { steps: o.dagger.2, seed: o.seed + 1 + round as u64, ..tc.clone() };
                    let every = (tc2.steps / 5).max(1);
                    t = train_vla_from(
                        t.vla.cfg.clone(),
                        t.vla.tokenizer.clone(),
                        Some(&t.vla.model),
                        &demos,
                        None,
                        &tc2,
                        |s, l| {
                            if s % every == 0 || s == 1 {
                                eprintln!("dagger {round} step {s}: loss {l:.4}");
                            }
                        },
                    )?;
                    eprintln!(
                        "dagger round {round}: {added} frames added ({} in all), {:.1} s",
                        demos.num_frames(),
                        td.elapsed().as_secs_f64()
                    );
                }
                if o.debug {
                    first_action_fit(&t.vla, &demos);
                }
                if let Some(dir) = &o.save {
                    t.vla.save(dir).map_err(|e| e.to_string())?;
                }
                t.vla
            }
        };
        for &k in &o.ks {
            evaluate(&o, &vla, k)?;
        }
        if o.encoder_steps > 0 {
            train_rl_token(&o, &vla)?;
        }
        Ok(())
    })();
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
