//! `g2a datagen`: record robot demonstrations, generate a human video for each, track
//! points on both, and write the paired dataset with its manifest, locally.

use std::path::PathBuf;

use clap::Args;
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use sim_workers::datagen::{DatagenConfig, jobs_for};
use sim_workers::{RecordSettings, RenderQuality, Split};

use super::sim::{SuiteArg, parse_seeds};

/// `g2a datagen`.
#[derive(Debug, Args)]
pub struct DatagenArgs {
    #[command(flatten)]
    suite: SuiteArg,
    /// Split: train (robot demos), teleop (co-training demos), or a level.
    #[arg(long, default_value = "train")]
    split: String,
    /// Comma-separated task names (default: every task of the split).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Episodes per task (seeds 0..N), unless --seeds is given.
    #[arg(long, default_value_t = 4)]
    episodes: u64,
    /// Seed range START..END.
    #[arg(long, value_name = "START..END")]
    seeds: Option<String>,
    /// Dataset folder.
    #[arg(long)]
    out: PathBuf,
    /// Image side, pixels.
    #[arg(long, default_value_t = 128)]
    size: u32,
    /// Frames per generated video.
    #[arg(long, default_value_t = 32)]
    frames: u32,
    /// Frame rate of generated videos.
    #[arg(long, default_value_t = 8.0)]
    fps: f64,
    /// Share of implausible generations (0 to 1).
    #[arg(long, default_value_t = 0.0)]
    implausible: f64,
    /// Query points per track set.
    #[arg(long, default_value_t = 128)]
    queries: usize,
    /// Share of query points on the manipulated object.
    #[arg(long, default_value_t = 0.5)]
    object_share: f64,
    /// Share of the generated videos' query points on the human hand, each in a frame that
    /// shows it (the rest on the first frame).
    #[arg(long, default_value_t = 0.0)]
    hand_share: f64,
    /// Threads; default: all cores.
    #[arg(long)]
    threads: Option<usize>,
    /// Print the manifest summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `g2a datagen`.
pub fn run(a: DatagenArgs) -> anyhow::Result<()> {
    let suite = a.suite.load()?;
    let split = Split::parse(&a.split)?;
    let seeds = parse_seeds(a.seeds.as_deref(), a.episodes)?;
    let jobs = jobs_for(&suite, split, &a.tasks, seeds)?;
    let cfg = DatagenConfig {
        jobs,
        record: RecordSettings { width: a.size, height: a.size, quality: RenderQuality::default() },
        video_frames: a.frames,
        video_fps: a.fps,
        implausible_rate: a.implausible,
        queries: a.queries,
        object_share: a.object_share,
        hand_share: a.hand_share,
    };
    cfg.check(&|field| format!("--{}", field.replace('_', "-"))).map_err(anyhow::Error::msg)?;
    let threads = a.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let bar = super::progress_bar(cfg.jobs.len() as u64, "datagen", "pairs");
    let start = std::time::Instant::now();
    let manifest = sim_workers::datagen::run(&suite, &cfg, &a.out, threads, &|_| bar.inc(1))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let mut by: std::collections::BTreeMap<String, (u32, u32, u32)> = Default::default();
    for p in &manifest.pairs {
        let e = by.entry(p.task.clone()).or_default();
        e.0 += 1;
        e.1 += u32::from(p.success);
        e.2 += u32::from(p.plausibility.is_plausible());
    }
    if a.json {
        let rows: Vec<_> = by
            .iter()
            .map(|(t, (n, ok, plaus))| serde_json::json!({"task": t, "pairs": n, "demo_successes": ok, "plausible_videos": plaus}))
            .collect();
        outln!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"out": a.out, "tasks": rows, "wall_secs": secs}))?
        )?;
        return Ok(());
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(["task", "pairs", "demo success", "plausible videos"]);
    for (task, (n, ok, plaus)) in &by {
        t.add_row([task.clone(), n.to_string(), format!("{ok}/{n}"), format!("{plaus}/{n}")]);
    }
    outln!("{t}")?;
    outln!("{} pairs in {secs:.1} s; manifest {}", manifest.pairs.len(), a.out.join("manifest.json").display())?;
    Ok(())
}
