//! `routerlt collect …`: data collected under privileged routing.

/// Collection commands.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Rollouts under privileged routing with frozen specialists: z_t, controller labels, privileged phases.
    Routing(RoutingArgs),
}

/// Arguments of `collect routing`.
#[derive(clap::Args, Debug)]
pub struct RoutingArgs {}

/// Run the command.
pub fn run(_cmd: Cmd) -> anyhow::Result<()> {
    anyhow::bail!("this stage is not built yet")
}
