//! `g2a`: the gen2act command line.

mod cmd;

use clap::{Parser, Subcommand};

/// gen2act: generate human videos, train a video-conditioned policy, evaluate it by
/// level of generalization.
#[derive(Debug, Parser)]
#[command(name = "g2a", version, about, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The MuJoCo tabletop simulator: tasks, recording, previews.
    Sim {
        #[command(subcommand)]
        command: cmd::sim::SimCommand,
    },
    /// Benchmarks that print figures.
    Bench {
        #[command(subcommand)]
        command: cmd::bench::BenchCommand,
    },
    /// Record demonstrations, generate human videos, track points: a paired dataset.
    Datagen(cmd::datagen::DatagenArgs),
    /// The main job on this machine: record demonstrations of every task and write previews.
    Demo(cmd::demo::DemoArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim { command } => cmd::sim::run(command),
        Command::Bench { command } => cmd::bench::run(command),
        Command::Datagen(args) => cmd::datagen::run(args),
        Command::Demo(args) => cmd::demo::run(args),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
