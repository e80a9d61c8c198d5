//! `routerlt`: train, route, evaluate and report RouteRLT on the embedded benchmark (and, through the bridge,
//! on real LIBERO / SmolVLA).

mod cmd;

use clap::{CommandFactory, FromArgMatches, Subcommand};
use std::process::ExitCode;

/// RouteRLT: learn when and which RL specialist should control a VLA policy.
#[derive(clap::Parser)]
#[command(name = "routerlt", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Quick end-to-end run on the embedded pick-place benchmark (the README's main command).
    Demo(cmd::demo::Args),
    /// Replay logged router posteriors (JSON lines on stdin) through a stabilizer η.
    Stabilize(cmd::stabilize::Args),
    /// Inspect the embedded environments (render a frame, …).
    #[command(subcommand)]
    Env(cmd::env::Cmd),
    /// Replay a JSON-lines action sequence in an env and print one JSON line per step.
    Replay(cmd::replay::Args),
    /// Collect scripted expert demonstrations into a LeRobotDataset v3.0 directory.
    Demos(cmd::demos::CliArgs),
    /// Training stages 1–4.
    #[command(subcommand)]
    Train(cmd::train::Cmd),
    /// Collect data under privileged routing (routing labels).
    #[command(subcommand)]
    Collect(cmd::collect::Cmd),
    /// Evaluate a method on held-out episodes.
    Eval(cmd::eval::CliArgs),
    /// Routing analysis from episode traces.
    Analyze(cmd::analyze::Args),
    /// Provenance audit of episode traces: every executed action from the owner's current plan.
    Audit(cmd::audit::Args),
    /// Run the paper's experiment end to end (all stages, every baseline, report).
    Reproduce(cmd::reproduce::Args),
    /// Serve an embedded env over the bridge protocol (what `--env libero:HOST:PORT` dials).
    #[command(subcommand)]
    Serve(cmd::serve::Cmd),
    /// Benchmarks with known answers or throughput figures.
    #[command(subcommand)]
    Bench(cmd::bench::Cmd),
}

fn main() -> ExitCode {
    let matches = Cli::command().get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    // Whether a subcommand's `--image-size` was typed (a remote env refuses a size it does not render).
    let typed = |sub: &str| {
        matches.subcommand_matches(sub).and_then(|m| m.value_source("image_size"))
            == Some(clap::parser::ValueSource::CommandLine)
    };
    let result = match cli.command {
        Command::Demos(mut a) => {
            a.remote.image_size_given = typed("demos");
            cmd::demos::run_cli(a)
        }
        Command::Eval(mut a) => {
            a.remote.image_size_given = typed("eval");
            cmd::eval::run_cli(a)
        }
        Command::Demo(a) => cmd::demo::run(a),
        Command::Stabilize(a) => cmd::stabilize::run(a),
        Command::Env(c) => cmd::env::run(c),
        Command::Replay(a) => cmd::replay::run(a),
        Command::Train(c) => cmd::train::run(c),
        Command::Collect(cmd::collect::Cmd::Routing(mut a)) => {
            a.image_size_given = matches
                .subcommand_matches("collect")
                .and_then(|m| m.subcommand_matches("routing"))
                .and_then(|m| m.value_source("image_size"))
                == Some(clap::parser::ValueSource::CommandLine);
            cmd::collect::routing(a)
        }
        Command::Collect(c) => cmd::collect::run(c),
        Command::Analyze(a) => cmd::analyze::run(a),
        Command::Audit(a) => cmd::audit::run(a),
        Command::Reproduce(a) => cmd::reproduce::run(a),
        Command::Serve(c) => cmd::serve::run(c),
        Command::Bench(c) => cmd::bench::run(c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<cmd::UsageError>().is_some() { ExitCode::from(2) } else { ExitCode::FAILURE }
        }
    }
}
