//! `routerlt train vla`: stage 1, the generalist by behaviour cloning.

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run the command.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("this stage is not built yet")
}
