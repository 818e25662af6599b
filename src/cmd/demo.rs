//! `g2a demo`: the main job on this machine for now. It records demonstrations of every
//! task in the suite (robot data, teleop data and each level) and writes previews.

use std::path::PathBuf;

use clap::Args;
use sim_workers::{Level, RecordSettings, Split};

use super::sim::{SuiteArg, jobs, preview, record_jobs, summarize};

/// `g2a demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    #[command(flatten)]
    suite: SuiteArg,
    /// Output folder.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Episodes per task and split.
    #[arg(long, default_value_t = 2)]
    episodes: u64,
}

/// Runs the demo.
pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    let suite = a.suite.load()?;
    let mut all = Vec::new();
    for split in [Split::Train, Split::Teleop].into_iter().chain(Level::ALL.map(Split::Eval)) {
        all.extend(jobs(&suite, "all", &split.to_string(), 0..a.episodes, None)?);
    }
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let start = std::time::Instant::now();
    let episodes = a.out.join("episodes");
    let recorded = record_jobs(&suite, &all, &episodes, RecordSettings::default(), threads)?;
    summarize(&recorded, start.elapsed().as_secs_f64(), false)?;
    let previews = a.out.join("previews");
    std::fs::create_dir_all(&previews)?;
    let mut seen = std::collections::BTreeSet::new();
    for r in &recorded {
        if seen.insert(r.job.task.clone()) {
            let out = previews.join(format!("{}.png", r.job.task));
            preview(&r.path, &out)?;
        }
    }
    println!(
        "episodes in {}, previews (first frame | rollout, animated PNG) in {}",
        episodes.display(),
        previews.display()
    );
    Ok(())
}
