//! `g2a demo`: the main job on this machine for now. It records demonstrations of every
//! task in the suite (robot data, teleop data and each level) with previews, then builds a
//! small paired dataset (robot demos, generated human videos, point tracks) from the robot
//! data split, with a preview of each task's generated video.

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
    outln!(
        "episodes in {}, previews (first frame | rollout, animated PNG) in {}",
        episodes.display(),
        previews.display()
    )?;

    let dataset = a.out.join("dataset");
    let cfg = sim_workers::datagen::DatagenConfig {
        jobs: sim_workers::datagen::jobs_for(&suite, Split::Train, &[], 0..a.episodes)?,
        record: RecordSettings::default(),
        video_frames: 32,
        video_fps: 8.0,
        implausible_rate: 0.2,
        queries: 128,
        object_share: 0.5,
        hand_share: 0.0,
    };
    let bar = super::progress_bar(cfg.jobs.len() as u64, "datagen", "pairs");
    let manifest = sim_workers::datagen::run(&suite, &cfg, &dataset, threads, &|_| bar.inc(1))?;
    bar.finish_and_clear();
    let mut shown = std::collections::BTreeSet::new();
    for rec in &manifest.pairs {
        if shown.insert(rec.task.clone()) {
            let (episode, pair) = sim_workers::datagen::read_checked(&dataset, rec)?;
            let first = &episode.first_frame;
            let frames: Vec<sim_workers::Frame> =
                pair.frames.iter().map(|f| sim_workers::preview::hstack(&[first, f])).collect();
            sim_workers::preview::write_apng(&previews.join(format!("{}_human.png", rec.task)), &frames, 8)?;
        }
    }
    let plausible = manifest.pairs.iter().filter(|p| p.plausibility.is_plausible()).count();
    outln!(
        "paired dataset: {} pairs ({plausible} with plausible videos) in {}; human-video previews in {}",
        manifest.pairs.len(),
        dataset.display(),
        previews.display()
    )?;
    Ok(())
}
