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
    // Without a terminal the bars do not draw: a line per task that starts or ends instead,
    // so that a log of the run says what ran when.
    let plain = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut seen: std::collections::BTreeMap<String, String> = std::collections::BTreeMap::new();
    let started = std::time::Instant::now();
    loop {
        let ControlReply::Status(s) =
            client_call(cluster, &Control::Status { pipeline: pipeline.map(str::to_string), counts_only: false })?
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
            if plain {
                for t in &p.tasks {
                    if let Some(l) = task_event(t, seen.get(&t.name).map(String::as_str), started.elapsed()) {
                        eprintln!("{l}");
                    }
                    seen.insert(t.name.clone(), t.state.clone());
                }
            }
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
            eprintln!("finished in {} wall", super::clock(started.elapsed()));
            if !failed.is_empty() {
                bail!("finished with failures: {}; `g2a logs TASK` shows why", failed.join(", "));
            }
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(interval_ms.max(50)));
    }
}

/// The line a task's new state is worth, `None` when it is not new or not an event (waiting):
/// `[h:mm:ss since the watch began] TASK leased by WORKER | completed | failed: ERROR | ...`.
fn task_event(t: &protocol::msg::TaskView, before: Option<&str>, at: Duration) -> Option<String> {
    if before == Some(t.state.as_str()) || matches!(t.state.as_str(), "ready" | "blocked") {
        return None;
    }
    let what = match t.state.as_str() {
        "leased" => format!("leased by {}", t.worker.as_deref().unwrap_or("a worker")),
        "completed" if t.cached => "from the cache".to_string(),
        "completed" => match t.ran_ms(0) {
            Some(ms) => format!("completed in {}", super::clock(Duration::from_millis(ms))),
            None => "completed".to_string(),
        },
        "failed" => format!("failed: {}", t.error.as_deref().unwrap_or("no reason given")),
        other => other.to_string(),
    };
    Some(format!("[{}] {} {what}", super::clock(at), t.name))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_task_is_logged_once_per_new_state_and_waiting_is_not_an_event() {
        let mut t = protocol::msg::TaskView {
            name: "p@2/train/0".into(),
            task: "p@2/train/0".parse().expect("task id"),
            state: "blocked".into(),
            attempt: 0,
            worker: None,
            error: None,
            cached: false,
            outputs: Vec::new(),
            progress: None,
            started_ms: None,
            finished_ms: None,
        };
        let at = Duration::from_secs(3725);
        assert_eq!(task_event(&t, None, at), None, "waiting is not an event");
        t.state = "leased".into();
        t.worker = Some("local-1".into());
        assert_eq!(task_event(&t, Some("ready"), at).as_deref(), Some("[1:02:05] p@2/train/0 leased by local-1"));
        assert_eq!(task_event(&t, Some("leased"), at), None, "the same state twice is one line");
        t.state = "failed".into();
        t.error = Some("out of memory".into());
        assert_eq!(task_event(&t, Some("leased"), at).as_deref(), Some("[1:02:05] p@2/train/0 failed: out of memory"));
        t.state = "completed".into();
        t.started_ms = Some(1_000);
        t.finished_ms = Some(1_000 + 754_000);
        assert_eq!(task_event(&t, Some("leased"), at).as_deref(), Some("[1:02:05] p@2/train/0 completed in 0:12:34"));
        t.cached = true;
        t.started_ms = None;
        assert_eq!(task_event(&t, None, at).as_deref(), Some("[1:02:05] p@2/train/0 from the cache"));
    }
}
