//! `routerlt train …`: the four training stages.

use super::{train_encoder, train_router, train_specialist, train_vla};

/// Training stages.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Stage 1: the generalist VLA by behaviour cloning.
    Vla(train_vla::Args),
    /// Stage 2: the RL-token representation encoder.
    Encoder(train_encoder::Args),
    /// Stage 3: an RL specialist, offline → online (boxed: its options outweigh the other stages' by far).
    Specialist(Box<train_specialist::Args>),
    /// Stage 4: the phase selector and the stabilizer grid search.
    Router(train_router::Args),
}

/// Run the stage.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Vla(a) => train_vla::run(a),
        Cmd::Encoder(a) => train_encoder::run(a),
        Cmd::Specialist(a) => train_specialist::run(*a),
        Cmd::Router(a) => train_router::run(a),
    }
}
