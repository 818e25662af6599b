//! `g2a`: the gen2act command line.

mod check;
mod cmd;

use clap::{Parser, Subcommand};

/// gen2act: generate human videos, train a video-conditioned policy, evaluate it by
/// level of generalization.
#[derive(Debug, Parser)]
#[command(name = "g2a", version, about, propagate_version = true)]
struct Cli {
    /// How daemons log (the coordinator's and the workers' lines, each attempt's with its
    /// task, attempt, worker and stage): `human` lines, or `json`, one object a line. The
    /// level comes from `RUST_LOG` (default `info` for gen2act, `warn` for the rest).
    #[arg(long, global = true, default_value = "human", env = "G2A_LOG_FORMAT")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

/// See [`Cli::log_format`].
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Human,
    Json,
}

/// Logs `tracing` events to standard error, as `format` says.
fn init_logging(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        EnvFilter::new("warn,gen2act=info,worker=info,coordinator=info,datagen=info,training=info,eval=info")
    });
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = cmd::LOG_FORMAT.set(match format {
        LogFormat::Human => "human",
        LogFormat::Json => "json",
    });
    let _ = match format {
        LogFormat::Human => builder.with_ansi(false).try_init(),
        LogFormat::Json => builder.json().with_current_span(true).with_span_list(false).try_init(),
    };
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
    /// Run the coordinator (scheduler, store, Zenoh router) until killed.
    Coordinator(cmd::cluster::CoordinatorArgs),
    /// Run a worker daemon until killed.
    Worker(cmd::cluster::WorkerArgs),
    /// Submit (or resubmit) a pipeline file.
    Submit(cmd::cluster::SubmitArgs),
    /// Pipelines, tasks and workers.
    Status(cmd::cluster::StatusArgs),
    /// Live progress of pipelines until they finish.
    Watch(cmd::observe::WatchArgs),
    /// A task's history: attempts, workers, errors, log lines.
    Logs(cmd::observe::LogsArgs),
    /// Cancel a pipeline's unfinished tasks.
    Cancel(cmd::cluster::PipelineCallArgs),
    /// Requeue a pipeline's failed tasks.
    RetryFailed(cmd::cluster::PipelineCallArgs),
    /// Live workers and their leases.
    Workers(cmd::cluster::WorkersArgs),
    /// Setting up a cluster: certificates for TLS.
    Cluster {
        #[command(subcommand)]
        command: cmd::certs::ClusterCommand,
    },
    /// Stored artifacts: list, download, garbage-collect.
    Artifacts {
        #[command(subcommand)]
        command: cmd::artifacts::ArtifactsCommand,
    },
    /// Record demonstrations, generate human videos, track points: a paired dataset.
    Datagen(cmd::datagen::DatagenArgs),
    /// The one-command pipeline: an embedded local cluster runs FILE, then the report.
    Run(cmd::run::RunArgs),
    /// The paper's tables from a pipeline's evaluation.
    Report(cmd::report::ReportArgs),
    /// Train a policy (Gen2Act or a baseline) locally on `g2a datagen` datasets.
    Train(cmd::train::TrainArgs),
    /// The main job on this machine: record demonstrations of every task and write previews.
    Demo(cmd::demo::DemoArgs),
}

fn main() {
    let cli = Cli::parse();
    init_logging(cli.log_format);
    let result = match cli.command {
        Command::Sim { command } => cmd::sim::run(command),
        Command::Bench { command } => cmd::bench::run(command),
        Command::Datagen(args) => cmd::datagen::run(args),
        Command::Coordinator(a) => cmd::cluster::coordinator(a),
        Command::Worker(a) => cmd::cluster::worker(a),
        Command::Submit(a) => cmd::cluster::submit(a),
        Command::Status(a) => cmd::cluster::status(a),
        Command::Watch(a) => cmd::observe::watch(a),
        Command::Logs(a) => cmd::observe::logs(a),
        Command::Cancel(a) => cmd::cluster::cancel(a),
        Command::RetryFailed(a) => cmd::cluster::retry_failed(a),
        Command::Workers(a) => cmd::cluster::workers(a),
        Command::Artifacts { command } => cmd::artifacts::artifacts(command),
        Command::Cluster { command } => cmd::certs::run(command),
        Command::Demo(args) => cmd::demo::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Run(args) => cmd::run::run(args),
        Command::Report(args) => cmd::report::run(args),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
