//! `g2a report PIPELINE`: the paper's tables from a pipeline's `eval` and `chain` tasks, as
//! Markdown and JSON, with the episode previews it links.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use clap::Args;
use protocol::msg::{Control, ControlReply};
use worker::chain::{CHAIN_FORMAT, CHAIN_VERSION, ChainShard};
use worker::eval::{EVAL_FORMAT, EVAL_VERSION, EvalShard};
use worker::report::Report;
use zenoh::Wait as _;

use super::cluster::{ClusterArgs, client_call};

/// `g2a report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The pipeline.
    pipeline: String,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Read this store folder, which no coordinator is serving, instead of asking the cluster
    /// (the coordinator's `--store`, or DIR/store after `g2a run --out DIR`).
    #[arg(long)]
    store: Option<PathBuf>,
    /// Also write report.md and report.json into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print JSON instead of Markdown.
    #[arg(long)]
    json: bool,
    /// Only this paired comparison, FIRST:SECOND by policy name (repeatable): any two
    /// policies evaluated on the same episodes; Holm's correction then counts only the chosen
    /// comparisons. Default: every Gen2Act policy against every other.
    #[arg(long, value_name = "FIRST:SECOND")]
    compare: Vec<String>,
}

/// `--compare` values as (first, second) policy names.
pub fn parse_compare(values: &[String]) -> anyhow::Result<Vec<(String, String)>> {
    values
        .iter()
        .map(|v| match v.split_once(':') {
            Some((a, b)) if !a.is_empty() && !b.is_empty() && !b.contains(':') => Ok((a.to_string(), b.to_string())),
            _ => bail!("`--compare {v}`: expected two policy names as FIRST:SECOND, for example `gen2act:rt1`"),
        })
        .collect()
}

/// What a pipeline's evaluation produced: the eval shards with the wall time of the attempt
/// that made each (from its lease to its completion, in the task's log), the chain shards,
/// and the previews by artifact id.
pub struct Collected {
    /// `eval` outputs.
    pub evals: Vec<(EvalShard, Option<f64>)>,
    /// `chain` outputs.
    pub chains: Vec<ChainShard>,
    /// Animated previews (PNG bytes) by artifact id.
    pub previews: BTreeMap<String, Vec<u8>>,
}

/// Where a report reads a pipeline's records from.
pub enum Source<'a> {
    /// A running cluster: calls to its coordinator, artifacts downloaded over Zenoh into a
    /// temporary cache.
    Cluster { args: &'a ClusterArgs, session: zenoh::Session, cache: blobstore::BlobStore, _dir: tempfile::TempDir },
    /// A store folder no coordinator is serving.
    Store(&'a coordinator::service::StoreReader),
}

impl<'a> Source<'a> {
    /// A running cluster, with a Zenoh session open to it.
    pub fn cluster(args: &'a ClusterArgs) -> anyhow::Result<Self> {
        let zc = coordinator::service::zenoh_config(args.zenoh_config.as_ref(), "client", &[], &args.connect)?;
        let session = zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let dir = tempfile::tempdir()?;
        let cache = blobstore::BlobStore::open(dir.path())?;
        Ok(Source::Cluster { args, session, cache, _dir: dir })
    }

    fn call(&self, call: &Control) -> anyhow::Result<ControlReply> {
        match self {
            Source::Cluster { args, .. } => client_call(args, call),
            Source::Store(reader) => Ok(reader.call(call)),
        }
    }

    fn bytes(&self, id: &protocol::ArtifactId) -> anyhow::Result<Vec<u8>> {
        match self {
            Source::Cluster { args, session, cache, .. } => {
                let got =
                    worker::transfer::download(session, &args.cluster, id, cache).map_err(|e| anyhow::anyhow!(e))?;
                Ok(std::fs::read(&got.path)?)
            }
            Source::Store(reader) => Ok(reader.artifacts().get(id)?),
        }
    }
}

/// Everything the `eval` and `chain` tasks of the current revision of `pipeline` produced,
/// those served from the cache (made by an earlier revision's task) included. A cluster's
/// session is closed when done, whatever the outcome.
pub fn collect(source: Source<'_>, pipeline: &str) -> anyhow::Result<Collected> {
    let got = collect_from(&source, pipeline);
    if let Source::Cluster { session, .. } = source {
        let _ = session.close().wait();
    }
    got
}

fn collect_from(source: &Source<'_>, pipeline: &str) -> anyhow::Result<Collected> {
    let st = match source.call(&Control::Status { pipeline: Some(pipeline.into()) })? {
        ControlReply::Status(st) => st,
        ControlReply::Refused(m) => bail!("{m}"),
        _ => bail!("unexpected reply to a status call"),
    };
    let Some(p) = st.pipelines.first() else { bail!("no pipeline named `{pipeline}`") };
    let mut out = Collected { evals: Vec::new(), chains: Vec::new(), previews: BTreeMap::new() };
    let outputs = p.tasks.iter().filter(|t| t.state == "completed").flat_map(|t| &t.outputs);
    for id in outputs {
        let ControlReply::Lineage(l) = source.call(&Control::Lineage { id: id.clone() })? else {
            continue;
        };
        if l.kind != "eval" && l.kind != "chain" {
            continue;
        }
        // The task that made it: this revision's, or the earlier one a cached task reuses.
        let task = &l.task;
        let bytes = source.bytes(id).with_context(|| format!("reading {} output {id}", l.kind))?;
        if !bytes.starts_with(b"{") {
            out.previews.insert(id.to_string(), bytes);
            continue;
        }
        if l.kind == "chain" {
            let shard: ChainShard = serde_json::from_slice(&bytes)
                .with_context(|| format!("chain output {id} of {task} is not a chain record"))?;
            // As eval records: older versions read with the fields they lack left empty.
            if shard.format != CHAIN_FORMAT || !(1..=CHAIN_VERSION).contains(&shard.version) {
                bail!(
                    "{task}: chain format {} v{} is not {CHAIN_FORMAT} v1 to v{CHAIN_VERSION} (a newer version: report with the g2a that wrote it)",
                    shard.format,
                    shard.version
                );
            }
            out.chains.push(shard);
            continue;
        }
        let shard: EvalShard = serde_json::from_slice(&bytes)
            .with_context(|| format!("eval output {id} of {task} is not an eval record"))?;
        if shard.format != EVAL_FORMAT {
            bail!("{task}: eval format {} is not {EVAL_FORMAT}", shard.format);
        }
        // Older records read as this version's with the fields they lack left empty; a newer
        // one has fields this build would drop.
        if !(1..=EVAL_VERSION).contains(&shard.version) {
            bail!(
                "{task}: eval records v{} are newer than this g2a reads (v1 to v{EVAL_VERSION}); report with the g2a that wrote them",
                shard.version
            );
        }
        let task_wall = match source.call(&Control::Logs { task: task.clone() })? {
            ControlReply::Logs(log) => {
                let mine: Vec<_> = log.events.iter().filter(|e| e.attempt == log.attempt).collect();
                let leased = mine.iter().find(|e| e.text.starts_with("leased")).map(|e| e.at_ms);
                let done = mine.iter().rev().find(|e| e.text.starts_with("completed")).map(|e| e.at_ms);
                leased.zip(done).map(|(a, b)| b.saturating_sub(a) as f64 / 1000.0)
            }
            _ => None,
        };
        out.evals.push((shard, task_wall));
    }
    if out.evals.is_empty() && out.chains.is_empty() {
        bail!(
            "pipeline `{pipeline}` (revision {}) has no completed `eval` or `chain` task yet; `g2a status {pipeline}` shows where it is",
            p.revision
        );
    }
    Ok(out)
}

/// The report of what was collected, with the share of the eval tasks' time spent outside
/// rollouts.
pub fn report_of(pipeline: &str, got: &Collected) -> anyhow::Result<Report> {
    let records: Vec<EvalShard> = got.evals.iter().map(|(s, _)| s.clone()).collect();
    let mut report = Report::from_shards(pipeline, &records, &got.chains).map_err(|e| anyhow::anyhow!(e))?;
    let walls: Option<Vec<f64>> = got.evals.iter().map(|(_, w)| *w).collect();
    if let Some(walls) = walls {
        let total: f64 = walls.iter().sum();
        if total > 0.0 {
            report.timing.outside_rollouts = Some((1.0 - report.timing.wall_s / total).clamp(0.0, 1.0));
        }
    }
    Ok(report)
}

/// Writes report.md, report.json and the previews the report links (`previews/PIPELINE/`, so
/// that another pipeline's previews in the same folder stay) into `dir`, each file whole or
/// not at all ([`super::write_whole`]). Replacing another pipeline's report there is said on
/// standard error, with how to write that one again.
pub fn write(report: &Report, previews: &BTreeMap<String, Vec<u8>>, dir: &Path) -> anyhow::Result<()> {
    if let Some(other) = reported_pipeline(dir).filter(|p| *p != report.pipeline) {
        eprintln!(
            "replacing the report of pipeline `{other}` in {} with `{}`'s (its results stay in the store: `g2a report {other} --out DIR`, with `--store` where no coordinator serves it, writes it again)",
            dir.display(),
            report.pipeline
        );
    }
    for p in &report.previews {
        let bytes = previews
            .get(&p.artifact)
            .with_context(|| format!("the preview {} of {} on {} was not downloaded", p.artifact, p.policy, p.what))?;
        // write_whole makes the preview's folder (`previews/PIPELINE/`) when it is missing.
        super::write_whole(&dir.join(&p.file), |part| std::fs::write(part, bytes))?;
    }
    let json = serde_json::to_vec_pretty(report)?;
    super::write_whole(&dir.join("report.md"), |part| std::fs::write(part, report.markdown()))?;
    super::write_whole(&dir.join("report.json"), |part| std::fs::write(part, &json))
}

/// The pipeline whose report `dir/report.json` is, if it holds one.
fn reported_pipeline(dir: &Path) -> Option<String> {
    let text = std::fs::read(dir.join("report.json")).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&text).ok()?;
    v["pipeline"].as_str().map(str::to_string)
}

/// Runs `g2a report`.
pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    let compare = parse_compare(&a.compare)?;
    let reader = a.store.as_deref().map(super::cluster::store_reader).transpose()?;
    let source = match &reader {
        Some(r) => Source::Store(r),
        None => Source::cluster(&a.cluster)?,
    };
    let got = collect(source, &a.pipeline)?;
    let mut report = report_of(&a.pipeline, &got)?;
    report.compare(&compare).map_err(|e| anyhow::anyhow!(e))?;
    if let Some(dir) = &a.out {
        write(&report, &got.previews, dir)?;
    }
    if a.json {
        super::write_stdout(format!("{}\n", serde_json::to_string_pretty(&report)?).as_bytes())?;
    } else {
        super::write_stdout(report.markdown().as_bytes())?;
    }
    Ok(())
}
