//! `routerlt env …`: inspect the embedded environments.

use anyhow::Context;
use routerlt_core::ResetOptions;
use routerlt_sim::{SimConfig, Task, render::encode_png_side_by_side};
use std::path::PathBuf;

/// `routerlt env` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Render the cameras of an env after reset to a PNG.
    Render(RenderArgs),
}

/// Arguments of `env render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Env name: pick-place or cable-insertion.
    #[arg(long)]
    pub task: Task,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output PNG (both cameras side by side: agent view, then wrist).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing PNG at the output path (anything else there is refused, with or without it).
    #[arg(long)]
    pub force: bool,
    /// Camera width and height in pixels.
    #[arg(long, default_value_t = 64)]
    pub size: u32,
    /// Run the scripted expert this many steps before rendering (0 = the reset frame).
    #[arg(long, default_value_t = 0)]
    pub expert_steps: u32,
    /// Reset options.
    #[command(flatten)]
    pub reset: ResetArgs,
}

/// Run the command.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Render(a) => render(a),
    }
}

fn render(a: RenderArgs) -> anyhow::Result<()> {
    if a.size == 0 || a.size > 1024 {
        routerlt::usage_bail!("--size {}: must be in 1..=1024", a.size);
    }
    let is_png = |b: &[u8]| b.starts_with(b"\x89PNG\r\n\x1a\n");
    super::check_file_out(&a.out, a.force, "a PNG image", is_png)?;
    let cfg = SimConfig { image_size: a.size, ..Default::default() };
    let mut env = a.task.make_env(&cfg)?;
    if env.spec().cameras.is_empty() {
        routerlt::usage_bail!("--task {}: this env has no cameras", a.task);
    }
    let opts = a.reset.options();
    let (mut obs, _) = match env.reset(a.seed, &opts) {
        Ok(x) => x,
        Err(e) => routerlt::usage_bail!("reset of {} failed: {e}", a.task),
    };
    for _ in 0..a.expert_steps {
        let act = env.expert_action();
        let s = env.step(&act)?;
        obs = s.observation;
        if s.terminated || s.truncated {
            break;
        }
    }
    let png = encode_png_side_by_side(&obs.images).context("encoding the PNG failed")?;
    super::check_file_out(&a.out, a.force, "a PNG image", is_png)?;
    routerlt_data::write_atomic(&a.out, &png).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("{} (seed {}, t {}): \"{}\" -> {}", a.task, a.seed, obs.t, obs.instruction, a.out.display());
    Ok(())
}

/// The reset options every env command accepts (`--protocol`, `--entry-state`, `--item`).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ResetArgs {
    /// Reset option `protocol` (cable-insertion: operator-aligned | autonomous).
    #[arg(long)]
    pub protocol: Option<String>,
    /// Reset option `entry_state` (pickup | insertion).
    #[arg(long)]
    pub entry_state: Option<String>,
    /// Reset option `task` (pick-place: the target item, e.g. "tomato sauce").
    #[arg(long)]
    pub item: Option<String>,
}

impl ResetArgs {
    /// As core's [`ResetOptions`].
    pub fn options(&self) -> ResetOptions {
        ResetOptions {
            protocol: self.protocol.clone(),
            entry_state: self.entry_state.clone(),
            task: self.item.clone(),
            ..Default::default()
        }
    }
}
