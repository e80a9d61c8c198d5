//! `routerlt env …`: inspect the embedded environments.

/// `routerlt env` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Render the cameras of an env after reset to a PNG.
    Render(RenderArgs),
}

/// Arguments of `env render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {}

/// Run the command.
pub fn run(_cmd: Cmd) -> anyhow::Result<()> {
    anyhow::bail!("this stage is not built yet")
}
