//! `routerlt train encoder`: stage 2, the RL-token encoder.

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run the command.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("this stage is not built yet")
}
