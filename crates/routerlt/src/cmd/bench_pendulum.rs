//! `routerlt bench pendulum`: the specialist learner with C = 1 on Pendulum-v1 (known answer).

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run the command.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("this stage is not built yet")
}
