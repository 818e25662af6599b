//! `g2a bench eval`: evaluation episodes per hour per core, and where an eval task's time
//! goes (physics and control, rendering, policy inference, human-video generation, policy
//! loading, scheduling), on a local cluster like `g2a run`'s.
//!
//! The pipeline it runs is `examples/bench_eval.toml` with the flags' numbers: a few expert
//! demos, their human videos, a `tiny` Gen2Act policy trained for a few steps (so its
//! episodes mostly run to their step limit, the costly case), then an `eval` stage on MG's
//! eight tasks with `--episodes` seeds each, sharded over the workers. Only the eval tasks
//! are measured.

use clap::Args;
use protocol::PipelineSpec;
use serde::Serialize;

use super::run::LocalCluster;

/// `g2a bench eval`.
#[derive(Debug, Args)]
pub struct EvalBenchArgs {
    /// Seeds per MG task (MG has 8 tasks).
    #[arg(long, default_value_t = 3)]
    episodes: u64,
    /// Worker daemons (one eval shard each).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Observation size, pixels.
    #[arg(long, default_value_t = 128)]
    size: u32,
    /// Training steps of the benchmarked policy.
    #[arg(long, default_value_t = 20)]
    steps: u64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// The figures.
#[derive(Debug, Clone, Serialize)]
pub struct EvalBench {
    /// Episodes run.
    pub episodes: usize,
    /// Control steps they took.
    pub control_steps: u64,
    /// Episodes per hour on one core, counting the rollouts only.
    pub episodes_per_hour_per_core: f64,
    /// The same counting all of the eval tasks' time.
    pub episodes_per_hour_per_core_all_in: f64,
    /// Seconds of eval task time (lease to completion, summed over tasks).
    pub task_seconds: f64,
    /// Shares of the eval tasks' time.
    pub physics: f64,
    /// Rendering the observations.
    pub render: f64,
    /// Policy inference (conditioning included).
    pub inference: f64,
    /// Generating the human videos.
    pub generation: f64,
    /// Fetching and loading the policy.
    pub loading: f64,
    /// Inside the executor, outside all of the above (resizing, previews, records).
    pub other: f64,
    /// Outside the executor: the lease's delivery, the output upload, the report (scheduling).
    pub scheduling: f64,
}

/// The benchmark's pipeline: `examples/bench_eval.toml` with the flags' numbers.
fn pipeline(a: &EvalBenchArgs) -> anyhow::Result<PipelineSpec> {
    let mut spec = PipelineSpec::parse(include_str!("../../examples/bench_eval.toml"), "examples/bench_eval.toml")?;
    for stage in &mut spec.stages {
        match stage.name.as_str() {
            "policy" => {
                stage.params.insert("steps".into(), toml::Value::Integer(i64::try_from(a.steps)?));
            }
            "eval" => {
                stage.shards = u32::try_from(a.workers)?;
                stage.params.insert("episodes".into(), toml::Value::Integer(i64::try_from(a.episodes)?));
                stage.params.insert("size".into(), toml::Value::Integer(i64::from(a.size)));
            }
            _ => {}
        }
    }
    Ok(spec)
}

/// Runs the benchmark.
pub fn run(a: EvalBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.episodes >= 1 && a.steps >= 1, "--episodes and --steps must be at least 1");
    let spec = pipeline(&a)?;
    let dir = tempfile::tempdir()?;
    eprintln!("benchmarking evaluation: {} workers, {} MG episodes at {}px...", a.workers, 8 * a.episodes, a.size);
    let cluster = LocalCluster::start(a.workers, dir.path(), "off", true)?;
    let got = cluster
        .run_pipeline(spec)
        .and_then(|()| super::report::collect(super::report::Source::cluster(&cluster.args)?, "bench-eval"));
    cluster.stop();
    let got = got?;
    let records: Vec<&eval::EpisodeRecord> = got.evals.iter().flat_map(|(s, _)| &s.episodes).collect();
    let sum = |f: fn(&eval::EpisodeRecord) -> f64| records.iter().map(|e| f(e)).sum::<f64>();
    let (rollouts, physics, render, inference) =
        (sum(|e| e.wall_s), sum(|e| e.physics_s), sum(|e| e.render_s), sum(|e| e.inference_s));
    let task_seconds: f64 = got
        .evals
        .iter()
        .map(|(_, w)| w.ok_or_else(|| anyhow::anyhow!("an eval task's wall time is missing from its log")))
        .sum::<anyhow::Result<f64>>()?;
    let timing = |f: fn(&eval::TaskTiming) -> f64| got.evals.iter().map(|(s, _)| f(&s.task_timing)).sum::<f64>();
    let (run_s, loading, generation) = (timing(|t| t.run_s), timing(|t| t.loading_s), timing(|t| t.generation_s));
    anyhow::ensure!(task_seconds > 0.0 && rollouts > 0.0, "the eval tasks recorded no time");
    let b = EvalBench {
        episodes: records.len(),
        control_steps: records.iter().map(|e| u64::from(e.steps)).sum(),
        episodes_per_hour_per_core: records.len() as f64 * 3600.0 / rollouts,
        episodes_per_hour_per_core_all_in: records.len() as f64 * 3600.0 / task_seconds,
        task_seconds,
        physics: physics / task_seconds,
        render: render / task_seconds,
        inference: inference / task_seconds,
        generation: generation / task_seconds,
        loading: loading / task_seconds,
        other: ((run_s - loading - generation - physics - render - inference) / task_seconds).max(0.0),
        scheduling: ((task_seconds - run_s) / task_seconds).max(0.0),
    };
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&b)?)?;
        return Ok(());
    }
    outln!("{} episodes, {} control steps, {:.1} s of eval tasks", b.episodes, b.control_steps, b.task_seconds)?;
    outln!("episodes/hour/core (rollouts)    {:>8.0}", b.episodes_per_hour_per_core)?;
    outln!("episodes/hour/core (all in)      {:>8.0}", b.episodes_per_hour_per_core_all_in)?;
    for (what, share) in [
        ("physics and control", b.physics),
        ("rendering", b.render),
        ("policy inference", b.inference),
        ("human-video generation", b.generation),
        ("policy loading", b.loading),
        ("other in the executor", b.other),
        ("scheduling (lease delivery, upload, report)", b.scheduling),
    ] {
        outln!("  {what:<42} {:>5.1}%  {:>8.3} s", 100.0 * share, share * b.task_seconds)?;
    }
    Ok(())
}
