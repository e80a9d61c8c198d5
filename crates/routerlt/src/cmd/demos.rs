//! `routerlt demos`: the flags of stage 0 and the bridge's, over [`routerlt::pipeline::demos`] (which documents
//! what is recorded and how).

use routerlt::pipeline::demos::{self, Collected, DemosStage, Source, check_out};
use std::path::PathBuf;

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Env: pick-place or cable-insertion.
    #[arg(long, default_value = "pick-place")]
    pub task: routerlt_sim::Task,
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
    pub out: PathBuf,
    /// Camera width and height in pixels.
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
    /// Keep only episodes that reached task success.
    #[arg(long)]
    pub successes_only: bool,
    /// Replace an existing dataset at --out (a folder with meta/info.json; nothing else is ever replaced).
    #[arg(long)]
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
    pub quiet: bool,
    /// DART demonstrations: execute the noisy expert action but record the expert's noise-free action as
    /// `action`, so the dataset shows corrections from perturbed states rather than the noise itself.
    #[arg(long)]
    pub dart: bool,
}

impl From<Args> for DemosStage {
    fn from(a: Args) -> Self {
        Self {
            task: a.task,
            episodes: a.episodes,
            noise: a.noise,
            seed: a.seed,
            out: a.out,
            image_size: a.image_size,
            successes_only: a.successes_only,
            force: a.force,
            item: a.item,
            protocol: a.protocol,
            quiet: a.quiet,
            dart: a.dart,
        }
    }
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

/// Run the command (embedded or remote env).
pub fn run_cli(cli: CliArgs) -> anyhow::Result<()> {
    run_checked(&cli.base.into(), &cli.remote)
}

/// [`run_cli`] on the converted configuration.
fn run_checked(a: &DemosStage, remote: &RemoteArgs) -> anyhow::Result<()> {
    if remote.env.is_none() && !a.task.is_manipulation() {
        routerlt::usage_bail!(
            "--task {}: expected pick-place or cable-insertion (the tasks with a scripted expert worth demonstrating)",
            a.task
        );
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
    let c = collect_with(a, remote)?;
    let d = &c.dataset;
    let rate = c.successes as f64 / c.run as f64;
    println!("dataset      {}", d.root.display());
    println!("episodes     {} kept of {} run", d.episodes, c.run);
    println!("frames       {}", d.frames);
    println!("success rate {:.1}% ({}/{})", 100.0 * rate, c.successes, c.run);
    println!("size on disk {:.2} MiB in {} data file(s)", d.bytes_on_disk as f64 / (1024.0 * 1024.0), d.data_files);
    if remote.env.is_some() {
        println!("retries      {} (episodes restarted on another endpoint)", c.retries);
        for l in &c.lost_endpoints {
            eprintln!("warning: lost an env endpoint: {l}");
        }
    }
    Ok(())
}

/// Collect `a` from the embedded env or, with `remote.env`, from a remote one: every endpoint of
/// `--env libero:H1:P1,H2:P2|@FILE`, one worker each.
///
/// `--max-steps` caps the episodes of either env (a CI check of the embedded one is kept short the same way).
pub fn collect_with(a: &DemosStage, remote: &RemoteArgs) -> anyhow::Result<Collected> {
    let existing = check_out(&a.out, a.force)?;
    let Some(endpoint) = &remote.env else {
        return demos::collect_from(a, demos::embedded_source(a)?, remote.max_steps, existing);
    };
    let list = super::remote::env_endpoints(endpoint)?;
    let envs = super::remote::connect_envs(&list, &remote.auth)?;
    if remote.image_size_given {
        super::remote::check_image_size(a.image_size, routerlt_core::Env::spec(&envs[0]), "--env", endpoint)?;
    }
    let sources = envs.into_iter().map(|e| Source::Remote(Box::new(e))).collect();
    demos::collect_from_sources(a, sources, remote.max_steps, existing)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use routerlt::pipeline::demos::{LIBERO_ROBOT_TYPE, dataset_config};
    use routerlt_data::lerobot::LeRobotDataset;
    use routerlt_sim::{SimConfig, make_env};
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
    pub(crate) fn args(out: PathBuf, episodes: u32) -> DemosStage {
        DemosStage {
            task: routerlt_sim::Task::PickPlace,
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
        let c = demos::collect(&args(out.clone(), 1)).unwrap();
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
        demos::collect(&x).unwrap();
        x.out = b.clone();
        demos::collect(&x).unwrap();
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
        demos::collect(&a).unwrap();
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
        a.task = routerlt_sim::Task::Pendulum;
        let e = run_checked(&a, &RemoteArgs::default()).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
    }

    fn cli(a: DemosStage) -> anyhow::Result<()> {
        run_checked(&a, &RemoteArgs { env: None, max_steps: 20, ..Default::default() })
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

    /// `demos --env libero:ADDRS` of 3 noisy episodes capped at 12 steps into `out` (the servers' 16 px).
    fn over_endpoints(out: PathBuf, addrs: &[String]) -> anyhow::Result<Collected> {
        let mut a = args(out, 3);
        a.noise = 0.1;
        let remote =
            RemoteArgs { env: Some(format!("libero:{}", addrs.join(","))), max_steps: 12, ..Default::default() };
        collect_with(&a, &remote)
    }

    #[test]
    fn demos_over_two_endpoints_write_the_files_of_one_and_survive_a_killed_endpoint() {
        use crate::cmd::eval::tests::{dying_server, expert_server};
        use crate::cmd::train_vla::tests::snapshot;
        let (a, b) = (expert_server(), expert_server());
        let d = tempfile::tempdir().unwrap();
        let one = over_endpoints(d.path().join("one"), &[a.addr().to_string()]).unwrap();
        let two = over_endpoints(d.path().join("two"), &[a.addr().to_string(), b.addr().to_string()]).unwrap();
        assert_eq!((one.run, one.dataset.episodes, one.retries, two.retries), (3, 3, 0, 0));
        let files = snapshot(&d.path().join("one"));
        assert!(files.keys().any(|f| f.ends_with("file-000.parquet")), "{:?}", files.keys());
        assert!(snapshot(&d.path().join("two")) == files, "two endpoints wrote other files than one");
        // The first endpoint dies at the 5th step of its first episode: that episode restarts from its reset on the
        // second, and the dataset is still the one endpoint's, byte for byte.
        let (dying, killer) = dying_server(5);
        let survived = over_endpoints(d.path().join("survived"), &[dying, b.addr().to_string()]).unwrap();
        killer.join().unwrap();
        assert_eq!((survived.retries, survived.lost_endpoints.len()), (1, 1), "{:?}", survived.lost_endpoints);
        assert!(snapshot(&d.path().join("survived")) == files, "a retried episode changed the dataset");
    }
}
