//! `routerlt train vla`: the flags of stage 1; the stage itself is [`routerlt::pipeline::train::vla`].

use routerlt::pipeline::train::vla::{Head, KeypointActivationArg, ProfileArg, VlaStage};
use std::path::PathBuf;

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Demonstration dataset (LeRobotDataset v3.0 directory).
    #[arg(long)]
    pub data: PathBuf,
    /// Output checkpoint folder (e.g. RUN/vla).
    #[arg(long)]
    pub out: PathBuf,
    /// Model size preset.
    #[arg(long, value_enum, default_value_t = ProfileArg::Default)]
    pub profile: ProfileArg,
    /// Action head.
    #[arg(long, value_enum, default_value_t = Head::Regression)]
    pub head: Head,
    /// H, the proposal horizon.
    #[arg(long, value_parser = super::bounded::<usize>(1, 1024), default_value_t = 50)]
    pub horizon: usize,
    /// Consecutive actions decoded from one action-expert token (must divide --horizon; 1 = one query per action).
    #[arg(long, value_parser = super::bounded::<usize>(1, 1024), default_value_t = 1)]
    pub actions_per_query: usize,
    /// Hidden width of the per-pixel keypoint stem (32: the demo profile's GELU stem).
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_WIDTH as u64), default_value_t = routerlt_learn::vla::KEYPOINT_HIDDEN)]
    pub keypoint_hidden: usize,
    /// Activation of the keypoint stem's hidden layer.
    #[arg(long, value_enum, default_value_t = KeypointActivationArg::Relu)]
    pub keypoint_activation: KeypointActivationArg,
    /// Optimizer steps (default: 3000 for the default profile, 60 for tiny).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Mini-batch size.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_BATCH as u64), default_value_t = 32)]
    pub batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Gradient shards per step, one thread each (the weights depend on this count, not on the cores).
    #[arg(long, value_parser = super::bounded::<usize>(1, 1024), default_value_t = 1)]
    pub grad_shards: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Held-out episodes (the last ones of the dataset) for the validation loss.
    #[arg(long, default_value_t = 0)]
    pub val_episodes: usize,
    /// Use only the first N episodes of the dataset.
    #[arg(long)]
    pub max_episodes: Option<usize>,
    /// DAgger rounds after behaviour cloning (0: plain BC). Needs `--task`.
    #[arg(long, default_value_t = 0)]
    pub dagger_rounds: usize,
    /// Generalist rollouts labelled by the expert per DAgger round.
    #[arg(long, default_value_t = 100)]
    pub dagger_episodes: usize,
    /// Fine-tuning steps per DAgger round (default: `--steps`).
    #[arg(long)]
    pub dagger_steps: Option<usize>,
    /// Embedded task of the DAgger rollouts (pick-place | cable-insertion).
    #[arg(long)]
    pub task: Option<routerlt_sim::Task>,
    /// Actions of each proposal the DAgger rollouts execute (C_VLA).
    #[arg(long, default_value_t = 10)]
    pub c_vla: usize,
    /// Replace an existing VLA checkpoint at the output folder (anything else there is refused, with or without it).
    #[arg(long)]
    pub force: bool,
    /// Train on actions outside the env's action bounds (warned about) instead of refusing the dataset.
    #[arg(long)]
    pub allow_out_of_range: bool,
}

impl From<Args> for VlaStage {
    fn from(a: Args) -> Self {
        Self {
            data: a.data,
            out: a.out,
            profile: a.profile,
            head: a.head,
            horizon: a.horizon,
            actions_per_query: a.actions_per_query,
            keypoint_hidden: a.keypoint_hidden,
            keypoint_activation: a.keypoint_activation,
            steps: a.steps,
            batch_size: a.batch_size,
            lr: a.lr,
            grad_shards: a.grad_shards,
            seed: a.seed,
            val_episodes: a.val_episodes,
            max_episodes: a.max_episodes,
            dagger_rounds: a.dagger_rounds,
            dagger_episodes: a.dagger_episodes,
            dagger_steps: a.dagger_steps,
            task: a.task,
            c_vla: a.c_vla,
            force: a.force,
            allow_out_of_range: a.allow_out_of_range,
        }
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    routerlt::pipeline::train::vla::run(&args.into())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cmd::UsageError;
    use routerlt::pipeline::train::vla::check_action_range;
    use routerlt_learn::vla::DemoSet;
    use std::collections::BTreeMap;
    use std::path::Path;
    use std::sync::OnceLock;

    /// One episode of two frames with the given actions, cameras at 2 px.
    fn demos_with(actions: [Vec<f32>; 2]) -> DemoSet {
        let mut set = DemoSet::new(vec!["agentview".into(), "wrist".into()], 2, 1, actions[0].len());
        let frames = actions
            .into_iter()
            .map(|action| routerlt_learn::vla::DemoFrame { images: vec![vec![0; 12]; 2], state: vec![0.0], action })
            .collect();
        set.push(routerlt_learn::vla::DemoEpisode { task: "t".into(), frames }).unwrap();
        set
    }

    #[test]
    fn actions_outside_the_env_bounds_are_refused_unless_allowed() {
        let spec =
            routerlt_sim::make_env("pick-place", &routerlt_sim::SimConfig { image_size: 8, ..Default::default() })
                .unwrap()
                .spec()
                .clone();
        let inside = spec.action_high.clone();
        let mut outside = spec.action_low.clone();
        outside[3] -= 0.5;
        let nowhere = Path::new("/nonexistent/demos");
        check_action_range(&demos_with([inside.clone(), inside.clone()]), nowhere, Some("pick-place"), false)
            .unwrap();
        let bad = demos_with([inside.clone(), outside]);
        let e = check_action_range(&bad, nowhere, Some("pick-place"), false).unwrap_err();
        assert!(e.downcast_ref::<UsageError>().is_some(), "{e}");
        let msg = e.to_string();
        assert!(msg.contains("episode 0 frame 1 component 3") && msg.contains("--allow-out-of-range"), "{msg}");
        check_action_range(&bad, nowhere, Some("pick-place"), true).unwrap();
        // No env known: only absurd magnitudes (a corrupted 1e30) are refused.
        let mut absurd = inside.clone();
        absurd[0] = 1e30;
        check_action_range(&demos_with([inside.clone(), inside.clone()]), nowhere, None, false).unwrap();
        let e = check_action_range(&demos_with([inside, absurd]), nowhere, None, false).unwrap_err().to_string();
        assert!(e.contains("no env known") && e.contains("1000000000000000000000000000000"), "{e}");
    }

    #[test]
    fn a_demos_dataset_is_checked_against_its_embodiments_bounds() {
        let d = tempfile::tempdir().unwrap();
        let data = d.path().join("demos");
        routerlt::pipeline::demos::collect(&crate::cmd::demos::tests::args(data.clone(), 1)).unwrap();
        let mut outside = vec![0.0; 7];
        outside[6] = 1.5;
        let e = check_action_range(&demos_with([vec![0.0; 7], outside]), &data, None, false).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(&format!("the action bounds of {}", routerlt_sim::EMBODIMENT)), "{msg}");
    }

    /// A tiny run directory shared by the `--out` tests of the training commands (read-only: a test that writes
    /// works on a copy): `demos/` (1 episode of 20 frames at 16 px), `vla/` (tiny, 2 steps), `encoder/` (2 steps)
    /// and a `report.json`, as a reproduction leaves them.
    pub(crate) fn run_dir() -> &'static Path {
        static RUN: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
        &RUN.get_or_init(|| {
            let d = tempfile::tempdir().unwrap();
            let run = d.path().join("run");
            let demos = crate::cmd::demos::tests::args(run.join("demos"), 1);
            let remote = crate::cmd::demos::RemoteArgs { env: None, max_steps: 20, ..Default::default() };
            crate::cmd::demos::collect_with(&demos, &remote).unwrap();
            super::run(vla_args(&run.join("demos"), &run.join("vla"), 0)).unwrap();
            crate::cmd::train_encoder::run(crate::cmd::train_encoder::tests::encoder_args(
                &run,
                &run.join("encoder"),
            ))
            .unwrap();
            std::fs::write(run.join("report.json"), br#"{"task": "pick-place", "methods": []}"#).unwrap();
            (d, run)
        })
        .1
    }

    /// `train vla --profile tiny --steps 2 --batch-size 8 --data DATA --out OUT --seed SEED`.
    pub(crate) fn vla_args(data: &Path, out: &Path, seed: u64) -> Args {
        Args {
            force: false,
            allow_out_of_range: false,
            data: data.to_path_buf(),
            out: out.to_path_buf(),
            profile: ProfileArg::Tiny,
            head: Head::Regression,
            horizon: 10,
            actions_per_query: 1,
            keypoint_hidden: 8,
            keypoint_activation: KeypointActivationArg::Relu,
            steps: Some(2),
            batch_size: 8,
            lr: 1e-3,
            grad_shards: 1,
            seed,
            val_episodes: 0,
            max_episodes: None,
            dagger_rounds: 0,
            dagger_episodes: 1,
            dagger_steps: None,
            task: None,
            c_vla: 10,
        }
    }

    /// Every file under `root` (relative path → bytes), folders as empty entries: what "untouched" compares.
    pub(crate) fn snapshot(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
        fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
            for e in std::fs::read_dir(dir).unwrap() {
                let p = e.unwrap().path();
                let rel = p.strip_prefix(root).unwrap().to_path_buf();
                if p.is_dir() {
                    out.insert(rel, Vec::new());
                    walk(root, &p, out);
                } else {
                    out.insert(rel, std::fs::read(&p).unwrap());
                }
            }
        }
        let mut out = BTreeMap::new();
        if root.is_dir() {
            walk(root, root, &mut out);
        } else {
            out.insert(PathBuf::new(), std::fs::read(root).unwrap());
        }
        out
    }

    /// A copy of the folder `from` at `to`.
    pub(crate) fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for (rel, bytes) in snapshot(from) {
            if from.join(&rel).is_dir() {
                std::fs::create_dir_all(to.join(rel)).unwrap();
            } else {
                std::fs::write(to.join(rel), bytes).unwrap();
            }
        }
    }

    /// The usage error (exit code 2) of `r`, as text.
    pub(crate) fn usage_error(r: anyhow::Result<()>) -> String {
        let e = r.unwrap_err();
        assert!(e.downcast_ref::<UsageError>().is_some(), "not a usage error: {e:#}");
        e.to_string()
    }

    #[test]
    fn train_vla_refuses_a_run_directory_as_out_and_leaves_it_untouched() {
        let run = run_dir();
        let parent = snapshot(run.parent().unwrap()).into_keys().collect::<Vec<_>>();
        let before = snapshot(run);
        // `train vla --data RUN/demos --out RUN` (meant RUN/vla), with and without `--force`.
        for force in [false, true] {
            let e = usage_error(super::run(Args { force, ..vla_args(&run.join("demos"), run, 1) }));
            assert!(
                e.starts_with(&format!("--out {}: holds demos/, encoder/, report.json, vla/", run.display())),
                "{e}"
            );
            assert!(e.contains("which is not a VLA checkpoint"), "{e}");
        }
        assert!(snapshot(run) == before, "the run directory changed");
        assert_eq!(snapshot(run.parent().unwrap()).into_keys().collect::<Vec<_>>(), parent, "a sibling appeared");
        // Its dataset and the encoder are not VLA checkpoints either.
        for other in ["demos", "encoder"] {
            let e = usage_error(super::run(vla_args(&run.join("demos"), &run.join(other), 1)));
            assert!(e.contains("which is not a VLA checkpoint"), "{e}");
        }
        assert!(snapshot(run) == before, "the run directory changed");
    }

    #[test]
    fn train_vla_refuses_a_plain_file_as_out_before_any_work() {
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("notes.txt");
        std::fs::write(&file, b"my notes").unwrap();
        // The data does not exist: the --out check comes first.
        let e = usage_error(run(vla_args(&d.path().join("no-such-dataset"), &file, 0)));
        assert_eq!(
            e,
            format!(
                "--out {}: is a plain file (8 bytes), not a folder; refusing to write a VLA checkpoint \
                 (config.json of kind `vla` + model.safetensors) over it (nothing was changed)",
                file.display()
            )
        );
        assert_eq!(std::fs::read(&file).unwrap(), b"my notes");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1, "no hidden copy of the file was left");
    }

    #[test]
    fn train_vla_replaces_a_vla_checkpoint_only_with_force_and_writes_an_empty_folder() {
        let run = run_dir();
        let d = tempfile::tempdir().unwrap();
        let vla = d.path().join("vla");
        copy_dir(&run.join("vla"), &vla);
        let before = snapshot(&vla);
        let e = usage_error(super::run(vla_args(&run.join("demos"), &vla, 7)));
        assert!(e.contains(": already holds a VLA checkpoint (config.json of kind `vla`"), "{e}");
        assert!(e.ends_with("pass --force to replace it (nothing was changed)"), "{e}");
        assert!(snapshot(&vla) == before);
        super::run(Args { force: true, ..vla_args(&run.join("demos"), &vla, 7) }).unwrap();
        assert!(snapshot(&vla) != before, "the checkpoint was retrained");
        routerlt_learn::vla::Vla::load(&vla, &routerlt_learn::default_device()).unwrap();
        let empty = d.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        super::run(vla_args(&run.join("demos"), &empty, 7)).unwrap();
        assert_eq!(snapshot(&empty).get(Path::new("config.json")), snapshot(&vla).get(Path::new("config.json")));
    }
}
