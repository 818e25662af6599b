//! `g2a watch` (live progress of pipelines) and `g2a logs TASK` (a task's history).

use std::time::Duration;

use anyhow::bail;
use clap::Args;
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use protocol::TaskId;
use protocol::msg::{Control, ControlReply, PipelineView, pipeline_finished};

use super::cluster::{ClusterArgs, client_call};

/// `g2a watch`.
#[derive(Debug, Args)]
pub struct WatchArgs {
    /// One pipeline (default: every pipeline).
    pipeline: Option<String>,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Refresh period, milliseconds.
    #[arg(long, default_value_t = 500)]
    interval_ms: u64,
    /// Keep watching after every pipeline has finished.
    #[arg(long)]
    follow: bool,
}

fn line(p: &PipelineView) -> String {
    let n = |k: &str| p.counts.get(k).copied().unwrap_or(0);
    let mut s = format!(
        "rev {} · {} leased · {} ready · {} blocked · {} failed · {} cancelled",
        p.revision,
        n("leased"),
        n("ready"),
        n("blocked"),
        n("failed"),
        n("cancelled")
    );
    if !p.waiting.is_empty() {
        s.push_str(" · waiting: ");
        s.push_str(&p.waiting.join("; "));
    }
    s
}

/// Shows a progress bar per pipeline until they finish; fails if any task failed.
pub fn watch(a: WatchArgs) -> anyhow::Result<()> {
    watch_pipelines(&a.cluster, a.pipeline.as_deref(), a.interval_ms, a.follow)
}

/// Live progress bars of `pipeline` (or every pipeline) until they finish (or forever with
/// `follow`); an error when any finished with failed tasks.
pub fn watch_pipelines(
    cluster: &ClusterArgs,
    pipeline: Option<&str>,
    interval_ms: u64,
    follow: bool,
) -> anyhow::Result<()> {
    let multi = MultiProgress::new();
    let style = ProgressStyle::with_template("{prefix:>16} [{bar:32}] {pos}/{len} {msg}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    let mut bars: std::collections::BTreeMap<String, ProgressBar> = std::collections::BTreeMap::new();
    loop {
        let ControlReply::Status(s) =
            client_call(cluster, &Control::Status { pipeline: pipeline.map(str::to_string) })?
        else {
            bail!("unexpected reply to a status call")
        };
        if let Some(p) = pipeline
            && s.pipelines.is_empty()
        {
            bail!("no pipeline named `{p}`");
        }
        for p in &s.pipelines {
            let bar = bars.entry(p.name.clone()).or_insert_with(|| {
                let b = multi.add(ProgressBar::new(0));
                b.set_style(style.clone());
                b.set_prefix(p.name.clone());
                b
            });
            // Leased tasks count by their reported progress, so long tasks move the bar too.
            let done: f64 = p
                .tasks
                .iter()
                .map(|t| match t.state.as_str() {
                    "completed" | "failed" | "cancelled" => 1.0,
                    "leased" => t.progress.unwrap_or(0.0),
                    _ => 0.0,
                })
                .sum();
            bar.set_length(p.tasks.len() as u64);
            bar.set_position(done.floor() as u64);
            bar.set_message(line(p));
        }
        let finished = !s.pipelines.is_empty() && s.pipelines.iter().all(pipeline_finished);
        if finished && !follow {
            for b in bars.values() {
                b.finish();
            }
            let failed: Vec<String> = s
                .pipelines
                .iter()
                .filter(|p| p.counts.get("failed").copied().unwrap_or(0) > 0)
                .map(|p| format!("{} ({} failed tasks)", p.name, p.counts.get("failed").copied().unwrap_or(0)))
                .collect();
            if !failed.is_empty() {
                bail!("finished with failures: {}; `g2a logs TASK` shows why", failed.join(", "));
            }
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(interval_ms.max(50)));
    }
}

/// `g2a logs`.
#[derive(Debug, Args)]
pub struct LogsArgs {
    /// The task, as `g2a status PIPELINE` lists it: pipeline@revision/stage/shard.
    task: String,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Read this store folder, which no coordinator is serving, instead of asking the cluster.
    #[arg(long)]
    store: Option<std::path::PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Prints a task's history: attempts, workers, errors and the attempts' log lines.
pub fn logs(a: LogsArgs) -> anyhow::Result<()> {
    let task: TaskId = a.task.parse().map_err(|e: String| anyhow::anyhow!(e))?;
    let log = match super::cluster::read_call(&a.cluster, a.store.as_deref(), &Control::Logs { task })? {
        ControlReply::Logs(l) => l,
        ControlReply::Refused(m) => bail!("{m}"),
        other => bail!("unexpected reply {other:?}"),
    };
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&log)?)?;
        return Ok(());
    }
    let t0 = log.events.first().map(|e| e.at_ms).unwrap_or(0);
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(["+s", "attempt", "worker", "event"]);
    for e in &log.events {
        t.add_row([
            format!("{:.3}", e.at_ms.saturating_sub(t0) as f64 / 1000.0),
            e.attempt.to_string(),
            e.worker.clone().unwrap_or_else(|| "-".into()),
            e.text.clone(),
        ]);
    }
    outln!("{} — {} (attempt {})", log.task, log.state, log.attempt)?;
    outln!("{t}")?;
    if let Some(live) = &log.live {
        outln!("now: {live}")?;
    }
    Ok(())
}
