//! `routerlt train router`: the flags of stage 4; the stage itself is [`routerlt::pipeline::train::router`].

use routerlt::pipeline::train::router::RouterStage;
use std::path::PathBuf;

/// Arguments of this command.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Run directory (reads RUN/routing, writes RUN/router).
    #[arg(long)]
    pub run: PathBuf,
    /// Routing dataset directory (default RUN/routing).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// W: latents per window.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_core::MAX_WINDOW as u64), default_value_t = 2)]
    pub window: usize,
    /// Δ: window stride in seconds (converted with the dataset's control rate; must be a multiple of Δ_r).
    #[arg(long, default_value_t = 0.5)]
    pub stride_seconds: f64,
    /// Δ_r: router query interval in control steps (default: the interval the dataset was collected with).
    #[arg(long)]
    pub delta_r: Option<usize>,
    /// Maximum epochs.
    #[arg(long, default_value_t = 100)]
    pub epochs: usize,
    /// Minibatch size.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_BATCH as u64), default_value_t = 256)]
    pub batch_size: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Early-stopping patience in epochs.
    #[arg(long, default_value_t = 15)]
    pub patience: usize,
    /// Seed of initialization and minibatch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stabilizer grid as JSON (`{"tau_enter": [...], "tau_exit": [...], "d_enter": [...], "d_exit": [...],
    /// "d_occ": [...]}`); default: the built-in grid.
    #[arg(long)]
    pub grid: Option<PathBuf>,
    /// Floor on validation entry recall.
    #[arg(long, default_value_t = 1.0)]
    pub recall_floor: f64,
    /// Ceiling on validation false entries per episode.
    #[arg(long, default_value_t = 0.1)]
    pub false_entry_ceiling: f64,
    /// Near-boundary tolerance k (steps) of the routing constraints.
    #[arg(long, default_value_t = 2)]
    pub tolerance: usize,
    /// Replace an existing router (`RUN/router`) at the output folder (anything else there is refused, with or without it).
    #[arg(long)]
    pub force: bool,
    /// Relabel rounds N (0: none): refit on labels from the deployed RouteRLT's own rollouts N times and write
    /// `RUN/router-relabel` instead of `RUN/router` (at most 10).
    #[arg(long, default_value_t = 0)]
    pub relabel_rounds: u32,
    /// Rollouts per relabel round (default: as many as the routing set's episodes).
    #[arg(long, requires = "relabel_rounds")]
    pub relabel_episodes: Option<usize>,
    /// Task variants the relabel rollouts take in turn (e.g. `--task "tomato sauce,butter"`; default: the routing
    /// set's, which `meta.json` records from format `/2` on).
    #[arg(long, value_delimiter = ',', requires = "relabel_rounds")]
    pub task: Vec<String>,
    /// Camera size of the relabel rollouts (default: the routing set's, else 64).
    #[arg(long, requires = "relabel_rounds")]
    pub image_size: Option<u32>,
}

impl From<Args> for RouterStage {
    fn from(a: Args) -> Self {
        Self {
            run: a.run,
            dataset: a.dataset,
            window: a.window,
            stride_seconds: a.stride_seconds,
            delta_r: a.delta_r,
            epochs: a.epochs,
            batch_size: a.batch_size,
            lr: a.lr,
            patience: a.patience,
            seed: a.seed,
            grid: a.grid,
            recall_floor: a.recall_floor,
            false_entry_ceiling: a.false_entry_ceiling,
            tolerance: a.tolerance,
            force: a.force,
            relabel_rounds: a.relabel_rounds,
            relabel_episodes: a.relabel_episodes,
            task: a.task,
            image_size: a.image_size,
        }
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    routerlt::pipeline::train::router::run(&args.into())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cmd::train_vla::tests::{snapshot, usage_error};
    use routerlt::pipeline::train::router::{RouterStage, UNAVAILABLE, check_out, out_dir};
    use routerlt_data::OutDir;
    use std::path::Path;

    /// `train router --run RUN --epochs 1` with every other flag at its default.
    pub(crate) fn args(run: &Path) -> Args {
        Args {
            force: false,
            run: run.to_path_buf(),
            dataset: None,
            window: 2,
            stride_seconds: 0.5,
            delta_r: None,
            epochs: 1,
            batch_size: 256,
            lr: 1e-3,
            patience: 15,
            seed: 0,
            grid: None,
            recall_floor: 1.0,
            false_entry_ceiling: 0.1,
            tolerance: 2,
            relabel_rounds: 0,
            relabel_episodes: None,
            task: Vec::new(),
            image_size: None,
        }
    }

    /// A router checkpoint at `dir` (config.json of kind `router` with a valid config, weights present).
    fn router_checkpoint(dir: &Path) {
        let cfg = routerlt_learn::router::RouterConfig {
            w: 2,
            stride: 10,
            delta_r: 5,
            d_z: 3,
            hidden: 4,
            controllers: 2,
            standardization: routerlt_learn::router::Standardization { mean: vec![0.0; 3], std: vec![1.0; 3] },
            eta: routerlt_core::StabilizerParams::default(),
            critical_phases: vec!["pickup".into()],
        };
        std::fs::create_dir_all(dir).unwrap();
        let env = serde_json::json!({"kind": "router", "format_version": 1, "config": cfg});
        std::fs::write(dir.join("config.json"), env.to_string()).unwrap();
        std::fs::write(dir.join("model.safetensors"), b"weights").unwrap();
    }

    #[test]
    fn relabel_options_without_rounds_or_beyond_the_limit_are_refused_before_anything_is_written() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        let e = usage_error(super::run(Args { relabel_episodes: Some(4), ..args(&run) }));
        assert!(e.contains("--relabel-rounds"), "{e}");
        let e = usage_error(super::run(Args { relabel_rounds: 11, ..args(&run) }));
        assert!(e.contains("--relabel-rounds 11") && e.contains("at most 10"), "{e}");
        let e = usage_error(super::run(Args { relabel_rounds: 1, relabel_episodes: Some(1), ..args(&run) }));
        assert!(e.contains("--relabel-episodes 1"), "{e}");
        // With rounds the output is RUN/router-relabel, and RUN/router is never touched.
        let e = usage_error(super::run(Args { relabel_rounds: 1, ..args(&run) }));
        assert!(e.starts_with("no routing dataset at"), "{e}");
        assert_eq!(
            out_dir(&RouterStage::from(Args { relabel_rounds: 1, ..args(&run) })),
            run.join("router-relabel")
        );
        assert_eq!(std::fs::read_dir(&run).unwrap().count(), 0, "nothing was written");
    }

    #[test]
    fn train_router_refuses_a_foreign_router_folder_and_a_file_and_leaves_them_untouched() {
        let d = tempfile::tempdir().unwrap();
        // `--run` pointed at a folder whose `router/` is not a router: a user's files, or a copied run directory.
        let run = d.path().join("run");
        std::fs::create_dir_all(run.join("router").join("vla")).unwrap();
        std::fs::write(run.join("router").join("report.json"), b"{}").unwrap();
        let before = snapshot(&run);
        for force in [false, true] {
            let e = usage_error(super::run(Args { force, ..args(&run) }));
            let want = format!(
                "{}: holds report.json, vla/, which is not a router checkpoint",
                run.join("router").display()
            );
            assert!(e.starts_with(&want), "{e}");
        }
        assert!(snapshot(&run) == before, "the folder changed");
        // RUN/router as a plain file: refused before the (missing) routing dataset is even looked for.
        let file_run = d.path().join("file-run");
        std::fs::create_dir(&file_run).unwrap();
        std::fs::write(file_run.join("router"), b"not a router").unwrap();
        let e = usage_error(super::run(args(&file_run)));
        assert!(e.contains("router: is a plain file (12 bytes), not a folder"), "{e}");
        assert_eq!(std::fs::read(file_run.join("router")).unwrap(), b"not a router");
        assert_eq!(std::fs::read_dir(&file_run).unwrap().count(), 1);
    }

    #[test]
    fn train_router_replaces_a_router_or_reproduces_note_only_with_force() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        router_checkpoint(&run.join("router"));
        let before = snapshot(&run);
        let e = usage_error(super::run(args(&run)));
        assert!(e.contains("already holds a router checkpoint") && e.contains("pass --force"), "{e}");
        assert!(snapshot(&run) == before);
        // With force the folder is accepted: the command goes on to the routing dataset (absent here).
        let e = usage_error(super::run(Args { force: true, ..args(&run) }));
        assert!(e.starts_with("no routing dataset at"), "{e}");
        assert!(snapshot(&run) == before, "nothing is replaced before a router is trained");
        // The note reproduce leaves when no router could be fitted is the router stage's own output.
        let note = d.path().join("note");
        std::fs::create_dir_all(note.join("router")).unwrap();
        std::fs::write(note.join("router").join(UNAVAILABLE), b"{}").unwrap();
        std::fs::write(note.join("router").join(".stage.json"), b"{}").unwrap();
        assert_eq!(check_out(&note.join("router"), true).unwrap(), OutDir::SameKind);
        // An empty RUN/router (what the stage runner hands `reproduce`'s router stage) is fine without force.
        let empty = d.path().join("empty");
        std::fs::create_dir_all(empty.join("router")).unwrap();
        assert_eq!(check_out(&empty.join("router"), false).unwrap(), OutDir::Empty);
    }
}
