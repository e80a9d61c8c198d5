//! The layout of a run directory, named once: every stage reads and writes its artifacts through these paths, so
//! a folder name lives in one place (DESIGN §5 documents the layout). A `RunDir` is a seed's directory
//! (`runs/<task>-<profile>/seed<S>`, or any folder `routerlt train …` is pointed at with `--run`).

use std::path::{Path, PathBuf};

/// A run directory: the trained stages of one seed and what was evaluated on them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir(PathBuf);

impl RunDir {
    /// The run directory at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self(root.into())
    }

    /// The folder itself.
    pub fn root(&self) -> &Path {
        &self.0
    }

    /// `demos/`: stage 0's demonstrations (a LeRobot dataset).
    pub fn demos(&self) -> PathBuf {
        self.0.join("demos")
    }

    /// `vla/`: stage 1's generalist π_vla.
    pub fn vla(&self) -> PathBuf {
        self.0.join("vla")
    }

    /// `encoder/`: stage 2's RL-token encoder (z_t).
    pub fn encoder(&self) -> PathBuf {
        self.0.join("encoder")
    }

    /// `specialist-<phase>/`: stage 3's deployed specialist π_k of `phase` (`full-trajectory` for the ablation).
    pub fn specialist(&self, phase: &str) -> PathBuf {
        self.0.join(format!("specialist-{phase}"))
    }

    /// `specialist-<phase>.train/`: the specialist's resumable training state and learning curve.
    pub fn specialist_train(&self, phase: &str) -> PathBuf {
        self.0.join(format!("specialist-{phase}.train"))
    }

    /// `routing/`: stage 4's routing labels, collected under privileged routing.
    pub fn routing(&self) -> PathBuf {
        self.0.join("routing")
    }

    /// `router/`: stage 4's phase selector f_φ and stabilizer η*.
    pub fn router(&self) -> PathBuf {
        self.0.join("router")
    }

    /// `router-relabel/`: the router refitted on labels from its own deployed rollouts (`routerlt-relabel`).
    pub fn router_relabel(&self) -> PathBuf {
        self.0.join("router-relabel")
    }

    /// `image-only/`: the image-only ablation's sibling run (the same generalist, its own encoder and stages).
    pub fn image_only(&self) -> RunDir {
        RunDir(self.0.join("image-only"))
    }

    /// `traces/`: the episode traces of every evaluation.
    pub fn traces(&self) -> PathBuf {
        self.0.join("traces")
    }

    /// `report.json`: every evaluated method's entry.
    pub fn report(&self) -> PathBuf {
        self.0.join("report.json")
    }
}

impl AsRef<Path> for RunDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::RunDir;
    use std::path::Path;

    #[test]
    fn the_layout_is_the_documented_one() {
        let r = RunDir::new("runs/x/seed0");
        let got = [
            r.demos(),
            r.vla(),
            r.encoder(),
            r.specialist("pickup"),
            r.specialist_train("pickup"),
            r.routing(),
            r.router(),
            r.router_relabel(),
            r.image_only().router(),
            r.traces(),
            r.report(),
        ];
        let want = [
            "demos",
            "vla",
            "encoder",
            "specialist-pickup",
            "specialist-pickup.train",
            "routing",
            "router",
            "router-relabel",
            "image-only/router",
            "traces",
            "report.json",
        ];
        for (g, w) in got.iter().zip(want) {
            assert_eq!(g, &Path::new("runs/x/seed0").join(w));
        }
    }
}
