//! `murmur`: the command-line front end over the `murmur` library. Thin: parse, wire,
//! print, plot.

mod cli;

use cli::{average, bench, describe, eval, export, render, replay, run, swarm, train};

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "murmur",
    version,
    about = "Learned, decentralized multi-robot flocking"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario in-process and print its metrics.
    Run(run::RunArgs),
    /// Run the world and one process per robot over the swarm runtime, supervised.
    Launch(swarm::LaunchArgs),
    /// The world process of a swarm run (started by `launch`, or by hand).
    World(swarm::WorldArgs),
    /// One robot's agent process of a swarm run (started by `launch`, or by hand).
    Agent(swarm::AgentArgs),
    /// Train a learned policy (PPO-AA by default) in-process.
    Train(train::TrainArgs),
    /// The paper's evaluation: every policy over a grid of scenarios and seeds; CSV, summary, plots.
    Eval(eval::EvalArgs),
    /// Average actor weights files of one network into one (a model soup of fine-tuned
    /// checkpoints).
    Average(average::AverageArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Check a recording (`--record FILE`) against the policies, or summarize its latency.
    Replay(replay::ReplayArgs),
    /// Draw a recording: obstacles, trajectories, collisions, target path (PNG or SVG).
    Render(render::RenderArgs),
    /// Copy a recording with the view channels Foxglove and Rerun draw (Foxglove's schemas).
    Export(export::ExportArgs),
    /// What a bridge that replaces the world needs: config hash, initial state, targets,
    /// obstacles, parameters and the step-0 frame's bytes (JSON with --json).
    Describe(describe::DescribeArgs),
}

fn main() -> ExitCode {
    murmur_runtime::supervise::default_sigpipe();
    // A bug must still end in one line, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!("murmur: internal error{at}: {msg}");
    }));
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(format!(
                    "warn,zenoh=error,{}=info",
                    murmur::recording::LIVE_LOG
                ))
            }),
        )
        // stderr, or a dashboard's log while `launch --top` owns the terminal.
        .with_writer(cli::logs::Logs)
        .init();
    // A process `murmur launch` started as its world or one of its agents.
    let mut bar = None;
    murmur::node::serve_if_node_with(&mut |k, total| {
        bar.get_or_insert_with(|| run::step_bar("world", total))
            .set_position(k)
    });
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help, --version and a bare `murmur` print as clap prints them.
        Err(e)
            if !e.use_stderr()
                || e.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand =>
        {
            e.exit()
        }
        // A bad flag or value: one line, clap's message without its usage and tips (which
        // --help gives).
        Err(e) => {
            let text = e.to_string();
            let message = text
                .lines()
                .map(str::trim)
                .take_while(|l| !l.starts_with("Usage:") && !l.starts_with("For more information"))
                .filter(|l| !l.is_empty() && !l.starts_with("tip:"))
                .collect::<Vec<_>>()
                .join(" ");
            eprintln!(
                "murmur: {} (see --help)",
                message.trim_start_matches("error: ")
            );
            return ExitCode::from(2);
        }
    };
    let result = match cli.command {
        Command::Run(args) => run::run(args),
        Command::Launch(args) => swarm::launch(args),
        Command::World(args) => swarm::world(args),
        Command::Agent(args) => swarm::agent(args),
        Command::Bench(cmd) => bench::bench(cmd),
        Command::Average(args) => average::run(args),
        Command::Train(args) => train::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Render(args) => render::run(args),
        Command::Export(args) => export::run(args),
        Command::Describe(args) => describe::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("murmur: error: {}", chain.join(": ").replace('\n', " "));
            // 1: a run a signal ended early (its report printed); 2: everything else.
            match e.downcast_ref::<murmur::Error>() {
                Some(murmur::Error::Interrupted(_)) => ExitCode::from(1),
                _ => ExitCode::from(2),
            }
        }
    }
}
