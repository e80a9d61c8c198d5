//! `routerlt bench …`: known-answer checks and throughput figures.

use super::{bench_pendulum, bench_torch};

/// Benchmarks.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Train the specialist learner on Pendulum-v1 and report the evaluation return.
    Pendulum(bench_pendulum::Args),
    /// Training throughput beside a PyTorch mirror (specialist update, generalist BC step), alternating rounds.
    TrainVsTorch(bench_torch::Args),
}

/// Run the benchmark.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Pendulum(a) => bench_pendulum::run(a),
        Cmd::TrainVsTorch(a) => bench_torch::run(a),
    }
}
