//! `g2a bench ...`: benchmarks that print figures.

use clap::{Args, Subcommand};

/// Subcommands of `g2a bench`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Physics steps/s, rendered frames/s and expert episodes/s per core.
    Sim(SimBenchArgs),
}

/// `g2a bench sim`.
#[derive(Debug, Args)]
pub struct SimBenchArgs {
    #[command(flatten)]
    suite: super::sim::SuiteArg,
    /// Repeats; figures are medians.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs a benchmark.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Sim(a) => {
            let suite = a.suite.load()?;
            eprintln!("benchmarking the simulator ({} repeats, single thread)...", a.repeats);
            let b = sim_workers::bench::run(&suite, a.repeats, 1)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!("physics steps/s            {:>10.0}", b.physics_steps_per_sec);
                println!("control steps/s (no render) {:>9.1}", b.control_steps_per_sec);
                println!("frames/s 128x128            {:>9.1}", b.frames_per_sec_128);
                println!("frames/s 224x224            {:>9.1}", b.frames_per_sec_224);
                println!("frames/s 128x128 shadows+MSAA {:>7.1}", b.frames_per_sec_128_shadows);
                println!("expert episodes/s per core  {:>9.2}  ({:.1} steps each; physics {:.0}%, render {:.0}%)", b.expert_episodes_per_sec, b.mean_episode_steps, b.physics_share * 100.0, b.render_share * 100.0);
                println!("(medians of {} repeats)", b.repeats);
            }
            Ok(())
        }
    }
}
