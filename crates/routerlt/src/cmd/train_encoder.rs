//! `routerlt train encoder`: the flags of stage 2; the stage itself is [`routerlt::pipeline::train::encoder`].

use routerlt::pipeline::train::encoder::EncoderStage;
use std::path::PathBuf;

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The trained generalist (RUN/vla).
    #[arg(long)]
    pub vla: PathBuf,
    /// Demonstration dataset (LeRobotDataset v3.0 directory).
    #[arg(long)]
    pub data: PathBuf,
    /// Output checkpoint folder (e.g. RUN/encoder).
    #[arg(long)]
    pub out: PathBuf,
    /// The image-only ablation: the encoder does not see the language tokens.
    #[arg(long)]
    pub image_only: bool,
    /// d_z.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_WIDTH as u64), default_value_t = 64)]
    pub d_z: usize,
    /// Optimizer steps.
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Mini-batch size.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_BATCH as u64), default_value_t = 64)]
    pub batch_size: usize,
    /// Learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames whose prefix is cached for training (evenly spaced over the dataset).
    #[arg(long, value_parser = super::bounded::<usize>(1, 1_000_000), default_value_t = 8000)]
    pub max_frames: usize,
    /// Held-out episodes (the last ones) for the reconstruction metric.
    #[arg(long, default_value_t = 5)]
    pub val_episodes: usize,
    /// Gradient shards per step, one thread each (the weights depend on this count, not on the cores).
    #[arg(long, value_parser = super::bounded::<usize>(1, 1024), default_value_t = 1)]
    pub grad_shards: usize,
    /// Weight of the keypoint tokens' squared error in the reconstruction loss, relative to every other token's 1
    /// (1: the paper's plain MSE).
    #[arg(long, default_value_t = 1.0)]
    pub keypoint_weight: f32,
    /// Replace an existing encoder checkpoint at the output folder (anything else there is refused, with or without it).
    #[arg(long)]
    pub force: bool,
}

impl From<Args> for EncoderStage {
    fn from(a: Args) -> Self {
        Self {
            vla: a.vla,
            data: a.data,
            out: a.out,
            image_only: a.image_only,
            d_z: a.d_z,
            steps: a.steps,
            batch_size: a.batch_size,
            lr: a.lr,
            seed: a.seed,
            max_frames: a.max_frames,
            val_episodes: a.val_episodes,
            grad_shards: a.grad_shards,
            keypoint_weight: a.keypoint_weight,
            force: a.force,
        }
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    routerlt::pipeline::train::encoder::run(&args.into())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cmd::train_vla::tests::{copy_dir, run_dir, snapshot, usage_error};
    use std::path::Path;

    /// `train encoder --vla RUN/vla --data RUN/demos --out OUT --steps 2 --d-z 8` on the tiny run.
    pub(crate) fn encoder_args(run: &Path, out: &Path) -> Args {
        Args {
            force: false,
            vla: run.join("vla"),
            data: run.join("demos"),
            out: out.to_path_buf(),
            image_only: false,
            d_z: 8,
            steps: 2,
            batch_size: 8,
            lr: 1e-3,
            seed: 0,
            max_frames: 20,
            val_episodes: 0,
            grad_shards: 1,
            keypoint_weight: 1.0,
        }
    }

    #[test]
    fn a_keypoint_weight_enters_the_stage_key_and_the_metrics_and_a_bad_one_is_refused_before_any_write() {
        let run = run_dir();
        let d = tempfile::tempdir().unwrap();
        let key = |w: f32| {
            let stage: EncoderStage = Args { keypoint_weight: w, ..encoder_args(run, d.path()) }.into();
            serde_json::to_value(&stage).unwrap()
        };
        assert!(
            key(1.0).get("keypoint_weight").is_none(),
            "weight 1 keeps the keys of runs from before the option"
        );
        assert_eq!(key(4.0)["keypoint_weight"], 4.0);
        for w in [0.0, -2.0, f32::NAN] {
            let out = d.path().join("bad");
            let e = usage_error(super::run(Args { keypoint_weight: w, ..encoder_args(run, &out) }));
            assert!(e.contains("--keypoint-weight"), "{e}");
            assert!(!out.exists(), "a refused weight wrote {}", out.display());
        }
        let out = d.path().join("weighted");
        super::run(Args { keypoint_weight: 4.0, ..encoder_args(run, &out) }).unwrap();
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        assert_eq!(m["keypoint_weight"], 4.0);
        let kinds: Vec<&str> =
            m["recon_by_kind"].as_array().unwrap().iter().map(|k| k["kind"].as_str().unwrap()).collect();
        assert!(kinds.contains(&"keypoint") && kinds.contains(&"patch"), "{kinds:?}");
    }

    #[test]
    fn train_encoder_refuses_a_run_directory_the_generalist_and_a_file_as_out() {
        let run = run_dir();
        let before = snapshot(run);
        for force in [false, true] {
            let e = usage_error(super::run(Args { force, ..encoder_args(run, run) }));
            assert!(e.starts_with(&format!("--out {}: holds demos/, encoder/", run.display())), "{e}");
            assert!(e.contains("which is not an encoder checkpoint"), "{e}");
            // `--out RUN/vla`: the generalist the encoder reads.
            let e = usage_error(super::run(Args { force, ..encoder_args(run, &run.join("vla")) }));
            assert!(e.contains("holds a checkpoint of kind `vla`: config.json, loss.csv"), "{e}");
        }
        assert!(snapshot(run) == before, "the run directory changed");
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("encoder");
        std::fs::write(&file, b"x").unwrap();
        let e = usage_error(super::run(encoder_args(&d.path().join("no-run"), &file)));
        assert!(
            e.contains("is a plain file (1 bytes), not a folder; refusing to write an encoder checkpoint"),
            "{e}"
        );
        assert_eq!(std::fs::read(&file).unwrap(), b"x");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn train_encoder_replaces_an_encoder_checkpoint_only_with_force() {
        let run = run_dir();
        let d = tempfile::tempdir().unwrap();
        let enc = d.path().join("encoder");
        copy_dir(&run.join("encoder"), &enc);
        let before = snapshot(&enc);
        let e = usage_error(super::run(encoder_args(run, &enc)));
        assert!(e.contains("already holds an encoder checkpoint") && e.contains("pass --force"), "{e}");
        assert!(snapshot(&enc) == before);
        let mut a = encoder_args(run, &enc);
        a.seed = 5;
        super::run(Args { force: true, ..a }).unwrap();
        assert!(snapshot(&enc) != before, "the encoder was retrained");
        routerlt_learn::encoder::FrozenEncoder::load(&enc, &routerlt_learn::default_device()).unwrap();
    }
}
