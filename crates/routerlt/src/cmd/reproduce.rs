//! `routerlt reproduce`: the paper's experiments end to end.

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run the command.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("this stage is not built yet")
}
