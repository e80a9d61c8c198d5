//! `routerlt demos`: scripted expert demonstrations into a LeRobotDataset v3.0 directory.
//!
//! Every episode is recorded by default, successful or not, with its outcome in the episodes table's `success`
//! column: failures are data too (for the router's labels, for analysing the expert) and dropping them is a
//! loader-side decision. `--successes-only` keeps only successful episodes, which is what behaviour cloning
//! usually trains on. The recorded action is the expert's action clamped to the env's bounds — exactly what the
//! env executed. The `controller` column is 0: the scripted expert stands in for the generalist's
//! demonstrator, not for any RL specialist.
//!
//! Episode `e` is reset with a seed drawn from `ChaCha8Rng(seed)`, so the same `--seed` reproduces the
//! dataset bit for bit, and datasets with different seeds do not share episodes.
//!
//! `--env libero:ADDR` records from a remote scene (real LIBERO through the bridge) instead, with the server's
//! privileged scripted expert (`EnvService.Expert`); `--max-steps` caps an episode (the last frame is then
//! marked done), which keeps a CI check of a slow renderer short.
//!
//! `--out` is checked before any episode runs ([`check_out`]): it may be absent, an empty folder, or (with
//! `--force`) a dataset to replace (a folder with `meta/info.json`); a run directory, a checkpoint, any other
//! folder or a plain file is refused (exit code 2) and left untouched, `--force` or not.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::{ControllerId, Env, EnvError, EnvSpec, ResetOptions};
use routerlt_data::lerobot::{DatasetConfig, DatasetSummary, DatasetWriter, FrameRecord};
use routerlt_data::{Existing, Expected, Shape};
use routerlt_sim::{SimConfig, SimEnv, make_env};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Tasks with a scripted expert worth demonstrating.
const DEMO_TASKS: &[&str] = &["pick-place", "cable-insertion"];

/// Arguments of this command.
#[derive(clap::Args, Debug, Serialize)]
pub struct Args {
    /// Env: pick-place or cable-insertion.
    #[arg(long, default_value = "pick-place")]
    pub task: String,
    /// Number of episodes to run (with --successes-only, fewer may be kept).
    #[arg(long, value_parser = super::bounded::<u32>(1, 100_000), default_value_t = 50)]
    pub episodes: u32,
    /// σ of the expert's Gaussian action noise (normalized action units).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f32,
    /// Seed of the episode seeds.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output dataset directory: new, empty, or (with --force) a dataset to replace.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// Camera width and height in pixels.
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
    /// Keep only episodes that reached task success.
    #[arg(long)]
    pub successes_only: bool,
    /// Replace an existing dataset at --out (a folder with meta/info.json; nothing else is ever replaced).
    #[arg(long)]
    #[serde(skip)]
    pub force: bool,
    /// Reset option `task`, the items taken in turn episode by episode (pick-place: target items, e.g.
    /// `--item "tomato sauce,butter,chocolate pudding"`); default: the env's choice per seed.
    #[arg(long, value_delimiter = ',')]
    pub item: Vec<String>,
    /// Reset option `protocol` (cable-insertion: operator-aligned | autonomous).
    #[arg(long)]
    pub protocol: Option<String>,
    /// Hide the progress bar.
    #[arg(long)]
    #[serde(skip)]
    pub quiet: bool,
    /// DART demonstrations: execute the noisy expert action but record the expert's noise-free action as
    /// `action`, so the dataset shows corrections from perturbed states rather than the noise itself.
    #[arg(long)]
    pub dart: bool,
}

/// The command line of `routerlt demos`: the embedded-benchmark arguments plus the bridge's.
#[derive(clap::Args, Debug)]
pub struct CliArgs {
    #[command(flatten)]
    pub base: Args,
    #[command(flatten)]
    pub remote: RemoteArgs,
}

/// Recording from a remote env through the bridge.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RemoteArgs {
    /// Record from a remote env instead of the embedded one: `libero:HOST:PORT` (`libero:` = loopback default).
    #[arg(long)]
    pub env: Option<String>,
    /// Stop an episode after this many steps (0 = the env's horizon).
    #[arg(long, default_value_t = 0)]
    pub max_steps: u64,
    /// The token and TLS trust of the env servers.
    #[command(flatten)]
    pub auth: super::remote::BridgeAuthArgs,
    /// Whether `--image-size` was given on the command line (a remote env renders at its server's size, so a
    /// size it does not render is refused rather than ignored).
    #[arg(skip)]
    pub image_size_given: bool,
}

/// What a collection run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Collected {
    /// Episodes run.
    pub run: u32,
    /// Of those, successful.
    pub successes: u32,
    /// The written dataset.
    pub dataset: DatasetSummary,
}

/// Run the command (embedded or remote env).
pub fn run_cli(cli: CliArgs) -> anyhow::Result<()> {
    let (a, remote) = (&cli.base, &cli.remote);
    if remote.env.is_none() && !DEMO_TASKS.contains(&a.task.as_str()) {
        routerlt::usage_bail!("--task {:?}: expected one of {}", a.task, DEMO_TASKS.join(", "));
    }
    if a.episodes == 0 {
        routerlt::usage_bail!("--episodes must be ≥ 1");
    }
    if !a.noise.is_finite() || a.noise < 0.0 {
        routerlt::usage_bail!("--noise {}: must be finite and ≥ 0", a.noise);
    }
    if a.image_size == 0 || a.image_size > 1024 {
        routerlt::usage_bail!("--image-size {}: must be in 1..=1024", a.image_size);
    }
    check_out(&a.out, a.force)?;
    let c = collect_from(a, remote)?;
    let d = &c.dataset;
    let rate = c.successes as f64 / c.run as f64;
    println!("dataset      {}", d.root.display());
    println!("episodes     {} kept of {} run", d.episodes, c.run);
    println!("frames       {}", d.frames);
    println!("success rate {:.1}% ({}/{})", 100.0 * rate, c.successes, c.run);
    println!("size on disk {:.2} MiB in {} data file(s)", d.bytes_on_disk as f64 / (1024.0 * 1024.0), d.data_files);
    Ok(())
}

/// Where demonstrations come from: the embedded sim or a remote env with a server-side scripted expert.
enum Source {
    Sim(Box<dyn SimEnv>),
    Remote(Box<routerlt_bridge::RemoteEnv>),
}

impl Source {
    fn env(&mut self) -> &mut dyn Env {
        match self {
            Self::Sim(e) => e.as_mut(),
            Self::Remote(e) => e.as_mut(),
        }
    }

    /// `(label, executed)`: with `dart` the embedded expert's clean action labels the frame while its noisy one
    /// is executed; otherwise both are the (noisy) expert action. A remote expert has no clean/noisy split.
    fn expert_action(&mut self, dart: bool) -> Result<(Vec<f32>, Vec<f32>), EnvError> {
        match self {
            Self::Sim(e) if dart => Ok(e.expert_action_pair()),
            Self::Sim(e) => {
                let a = e.expert_action();
                Ok((a.clone(), a))
            }
            Self::Remote(e) => {
                let a = e.expert_action()?;
                Ok((a.clone(), a))
            }
        }
    }
}

/// Connect to `--env libero:ADDR`.
pub fn connect_remote_env(
    endpoint: &str,
    auth: &super::remote::BridgeAuthArgs,
) -> anyhow::Result<routerlt_bridge::RemoteEnv> {
    let list = super::remote::env_endpoints(endpoint)?;
    if list.len() > 1 {
        routerlt::usage_bail!("--env lists {} endpoints; this command drives one", list.len());
    }
    super::remote::connect_env(&list[0], auth)
}

/// Whether `demos` may write `out`, and how the dataset writer must treat what is there: absent, an empty folder,
/// or (with `force`) a dataset (`meta/info.json`). Anything else is a usage error naming the path and what it
/// holds.
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<Existing> {
    let expected = Expected { what: "a dataset (meta/info.json)", shape: Shape::Dataset, flag: "--force" };
    match routerlt_data::check_out_dir(out, &expected, force) {
        Ok(o) => Ok(o.existing()),
        Err(e) => routerlt::usage_bail!("--out {e}"),
    }
}

/// LeRobot's `robot_type` of datasets recorded from real LIBERO (`--env libero:…`): its robot, a Franka Panda,
/// named as LeRobot's own LIBERO datasets name it.
pub const LIBERO_ROBOT_TYPE: &str = "panda";

/// How episodes of `spec` are stored. `robot_type` is the embodiment, not the task, and phases are indices into
/// [`routerlt_sim::PHASE_VOCABULARY`] whenever the env's phases are all in it (the embedded tasks, LIBERO): a
/// pick-place and a cable dataset then have the same `robot_type` and features, which LeRobot's merge requires.
pub fn dataset_config(spec: &EnvSpec) -> anyhow::Result<DatasetConfig> {
    let mut config = DatasetConfig::from_spec(spec)?;
    if routerlt_sim::EMBODIMENT_TASKS.contains(&spec.name.as_str()) {
        config.robot_type = Some(routerlt_sim::EMBODIMENT.into());
    } else if spec.name.starts_with("libero:") {
        config.robot_type = Some(LIBERO_ROBOT_TYPE.into());
    }
    let vocab = routerlt_sim::PHASE_VOCABULARY;
    if spec.phase_names.iter().all(|p| vocab.contains(&p.as_str())) {
        config = config.with_phase_vocabulary(&vocab)?;
    }
    Ok(config)
}

/// Collect the episodes of `a` into `a.out` (the body of the command, callable from tests and the pipeline).
pub fn collect(a: &Args) -> anyhow::Result<Collected> {
    collect_from(a, &RemoteArgs::default())
}

/// [`collect`] from the embedded env or, with `remote.env`, from a remote one.
pub fn collect_from(a: &Args, remote: &RemoteArgs) -> anyhow::Result<Collected> {
    let existing = check_out(&a.out, a.force)?;
    let mut source = match &remote.env {
        Some(endpoint) => Source::Remote(Box::new(connect_remote_env(endpoint, &remote.auth)?)),
        None => {
            let sim = SimConfig { image_size: a.image_size, expert_noise: a.noise, ..Default::default() };
            Source::Sim(make_env(&a.task, &sim)?)
        }
    };
    let spec = source.env().spec().clone();
    if let Some(endpoint) = &remote.env
        && remote.image_size_given
    {
        super::remote::check_image_size(a.image_size, &spec, endpoint)?;
    }
    let config = dataset_config(&spec)?;
    let mut writer = DatasetWriter::create(&a.out, config, existing)
        .with_context(|| format!("creating dataset {}", a.out.display()))?;
    let base = ResetOptions { protocol: a.protocol.clone(), ..Default::default() };
    let opts_of = |e: u32| base.for_episode(&a.item, u64::from(e));

    let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(a.episodes as u64) };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} demos [{bar:30}] {pos}/{len} episodes {msg} ({elapsed}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    let mut seeds = ChaCha8Rng::seed_from_u64(a.seed);
    let (mut successes, mut frames) = (0u32, 0u64);
    for e in 0..a.episodes {
        let seed = seeds.next_u64();
        let (mut obs, mut info) =
            source.env().reset(seed, &opts_of(e)).with_context(|| format!("reset of episode {e} (seed {seed})"))?;
        let mut success = false;
        loop {
            let (mut label, mut action) =
                source.expert_action(a.dart).with_context(|| format!("episode {e} step {}", obs.t))?;
            spec.clamp_action(&mut label);
            spec.clamp_action(&mut action);
            let step = source.env().step(&action).with_context(|| format!("episode {e} step {}", obs.t))?;
            let capped = remote.max_steps > 0 && obs.t + 1 >= remote.max_steps;
            let done = step.terminated || step.truncated || capped;
            writer.add_frame(&FrameRecord {
                observation: &obs,
                action: &label,
                reward: step.reward,
                done,
                privileged_phase: info.privileged_phase,
                controller: ControllerId::GENERALIST,
            })?;
            success |= step.info.stages.success;
            frames += 1;
            obs = step.observation;
            info = step.info;
            if done {
                break;
            }
        }
        successes += u32::from(success);
        if a.successes_only && !success {
            writer.discard_episode();
        } else {
            writer.end_episode(success)?;
        }
        bar.inc(1);
        bar.set_message(format!("{frames} frames, success {successes}/{}", e + 1));
    }
    bar.finish_and_clear();
    if writer.episodes().is_empty() {
        anyhow::bail!("no successful episode among {} (nothing written to {})", a.episodes, a.out.display());
    }
    let dataset = writer.finish().with_context(|| format!("writing dataset {}", a.out.display()))?;
    Ok(Collected { run: a.episodes, successes, dataset })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use routerlt_data::lerobot::LeRobotDataset;
    use std::path::Path;

    fn dir_size(p: &Path) -> std::io::Result<u64> {
        let mut total = 0;
        for e in std::fs::read_dir(p)? {
            let e = e?;
            let m = e.metadata()?;
            total += if m.is_dir() { dir_size(&e.path())? } else { m.len() };
        }
        Ok(total)
    }

    /// `episodes` noiseless pick-place demonstrations at 16 px into `out`, quietly (other commands' tests build
    /// their datasets with it too).
    pub(crate) fn args(out: PathBuf, episodes: u32) -> Args {
        Args {
            task: "pick-place".into(),
            episodes,
            noise: 0.0,
            seed: 3,
            out,
            image_size: 16,
            successes_only: false,
            force: false,
            item: Vec::new(),
            protocol: None,
            quiet: true,
            dart: false,
        }
    }

    #[test]
    fn one_expert_episode_is_recorded_and_reads_back() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("demos");
        let c = collect(&args(out.clone(), 1)).unwrap();
        let ds = LeRobotDataset::open(&out).unwrap();
        assert_eq!(ds.info().total_frames, c.dataset.frames);
        assert_eq!(ds.episodes()[0].success, Some(c.successes == 1));
        assert_eq!(ds.image_keys().len(), 2);
        let ep = ds.read_episode(0).unwrap();
        assert_eq!(ep.done.as_ref().unwrap().last(), Some(&true));
        assert!(ep.privileged_phase.as_ref().unwrap().iter().all(|p| *p >= 0), "pick-place labels every step");
        assert_eq!(dir_size(&out).unwrap(), c.dataset.bytes_on_disk);
    }

    #[test]
    fn same_seed_gives_identical_dataset_files() {
        let d = tempfile::tempdir().unwrap();
        let (a, b) = (d.path().join("a"), d.path().join("b"));
        let mut x = args(a.clone(), 2);
        x.noise = 0.1;
        collect(&x).unwrap();
        x.out = b.clone();
        collect(&x).unwrap();
        for f in ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/stats.json"]
        {
            assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{f}");
        }
    }

    #[test]
    fn items_are_taken_in_turn_episode_by_episode() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("demos");
        let mut a = args(out.clone(), 3);
        a.item = vec!["butter".into(), "milk".into()];
        collect(&a).unwrap();
        let ds = LeRobotDataset::open(&out).unwrap();
        let items: Vec<&str> = ds.episodes().iter().map(|e| e.tasks[0].as_str()).collect();
        assert_eq!(
            items,
            [
                "pick up the butter and place it in the basket",
                "pick up the milk and place it in the basket",
                "pick up the butter and place it in the basket"
            ]
        );
    }

    /// LeRobot merges datasets only when fps, robot_type and features are equal.
    #[test]
    fn pick_place_and_cable_datasets_have_one_schema_and_libero_its_own_robot() {
        let sim = SimConfig { image_size: 16, ..Default::default() };
        let spec = |t: &str| make_env(t, &sim).unwrap().spec().clone();
        let (pp, cable) =
            (dataset_config(&spec("pick-place")).unwrap(), dataset_config(&spec("cable-insertion")).unwrap());
        assert_eq!(pp.robot_type.as_deref(), Some(routerlt_sim::EMBODIMENT));
        assert_eq!((pp.fps, &pp.robot_type, pp.features()), (cable.fps, &cable.robot_type, cable.features()));
        assert_eq!(pp.phase_map, [0, 1, 2, 3]);
        assert_eq!(cable.phase_map, [0, 1, 2, 4, 5]);
        let mut libero = spec("pick-place");
        libero.name = "libero:libero_object".into();
        let l = dataset_config(&libero).unwrap();
        assert_eq!(l.robot_type.as_deref(), Some(LIBERO_ROBOT_TYPE));
        assert_eq!(l.features()["privileged_phase"], pp.features()["privileged_phase"]);
        // An env with phases outside the vocabulary keeps its own list rather than failing.
        libero.phase_names = vec!["reach".into(), "grasp".into()];
        let own = dataset_config(&libero).unwrap();
        assert_eq!(
            (own.phase_names.as_slice(), own.phase_map.as_slice()),
            (&["reach".to_string(), "grasp".into()][..], &[][..])
        );
    }

    #[test]
    fn bad_task_is_a_usage_error() {
        let d = tempfile::tempdir().unwrap();
        let mut a = args(d.path().join("x"), 1);
        a.task = "pendulum".into();
        let e = run_cli(CliArgs { base: a, remote: RemoteArgs::default() }).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
    }

    fn cli(a: Args) -> anyhow::Result<()> {
        run_cli(CliArgs { base: a, remote: RemoteArgs { env: None, max_steps: 20, ..Default::default() } })
    }

    #[test]
    fn demos_force_refuses_a_run_directory_and_a_file_and_leaves_them_untouched() {
        use crate::cmd::train_vla::tests::{run_dir, snapshot, usage_error};
        let run = run_dir();
        let before = snapshot(run);
        for force in [false, true] {
            for out in [run.to_path_buf(), run.join("vla")] {
                let mut a = args(out.clone(), 1);
                a.force = force;
                let e = usage_error(cli(a));
                assert!(e.starts_with(&format!("--out {}: holds ", out.display())), "{e}");
                assert!(e.contains("which is not a dataset (meta/info.json)"), "{e}");
            }
        }
        assert!(snapshot(run) == before, "the run directory changed");
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("demos");
        std::fs::write(&file, b"keep").unwrap();
        let mut a = args(file.clone(), 1);
        a.force = true;
        let e = usage_error(cli(a));
        assert!(e.contains("is a plain file (4 bytes), not a folder"), "{e}");
        assert_eq!(std::fs::read(&file).unwrap(), b"keep");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn demos_replace_a_dataset_only_with_force_and_write_an_empty_folder() {
        use crate::cmd::train_vla::tests::{copy_dir, run_dir, snapshot, usage_error};
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("demos");
        copy_dir(&run_dir().join("demos"), &out);
        let before = snapshot(&out);
        let e = usage_error(cli(args(out.clone(), 1)));
        let want = "already holds a dataset (meta/info.json); pass --force to replace it (nothing was changed)";
        assert!(e.ends_with(want), "{e}");
        assert!(snapshot(&out) == before);
        let mut a = args(out.clone(), 1);
        a.force = true;
        a.seed = 11;
        cli(a).unwrap();
        assert!(snapshot(&out) != before, "the dataset was replaced");
        LeRobotDataset::open(&out).unwrap();
        let empty = d.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        cli(args(empty.clone(), 1)).unwrap();
        LeRobotDataset::open(&empty).unwrap();
        let names: Vec<_> = std::fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 2, "no temporary or old folder is left: {names:?}");
    }
}
