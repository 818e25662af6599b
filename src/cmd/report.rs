//! `g2a report PIPELINE`: the paper's tables from a pipeline's `eval` and `chain` tasks, as
//! Markdown and JSON, with the episode previews it links.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use clap::Args;
use protocol::msg::{Control, ControlReply};
use report::{Collected, Report};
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
}

impl report::Store for Source<'_> {
    fn call(&self, call: &Control) -> Result<ControlReply, Box<dyn std::error::Error + Send + Sync>> {
        match self {
            Source::Cluster { args, .. } => Ok(client_call(args, call)?),
            Source::Store(reader) => Ok(reader.call(call)),
        }
    }

    fn bytes(&self, id: &protocol::ArtifactId) -> Result<Vec<u8>, Box<dyn std::error::Error + Send + Sync>> {
        match self {
            Source::Cluster { args, session, cache, .. } => {
                let got = worker::transfer::download(session, &args.cluster, id, cache, &args.token())?;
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
    let got = report::collect(&source, pipeline);
    if let Source::Cluster { session, .. } = source {
        let _ = session.close().wait();
    }
    Ok(got?)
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
    if !report.failures.is_empty() {
        let figure = report.failure_figure();
        super::write_whole(&dir.join(report.failure_figure_file()), |part| std::fs::write(part, &figure))?;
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
    let mut report = got.report(&a.pipeline)?;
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
