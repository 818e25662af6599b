//! `g2a report PIPELINE`: the paper's tables from a pipeline's `eval` tasks, as Markdown and
//! JSON.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use clap::Args;
use protocol::msg::{Control, ControlReply};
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
    /// Also write report.md and report.json into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print JSON instead of Markdown.
    #[arg(long)]
    json: bool,
}

/// The eval shards of the current revision of `pipeline`.
pub fn eval_shards(cluster: &ClusterArgs, pipeline: &str) -> anyhow::Result<Vec<EvalShard>> {
    let ControlReply::Status(st) = client_call(cluster, &Control::Status { pipeline: Some(pipeline.into()) })? else {
        bail!("unexpected reply to a status call")
    };
    let Some(p) = st.pipelines.first() else { bail!("no pipeline named `{pipeline}`") };
    let ControlReply::Artifacts(list) = client_call(cluster, &Control::Artifacts)? else {
        bail!("unexpected reply to an artifacts call")
    };
    let zc = coordinator::service::zenoh_config(cluster.zenoh_config.as_ref(), "client", &[], &cluster.connect)?;
    let session = zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let tmp = tempfile::tempdir()?;
    let cache = blobstore::BlobStore::open(tmp.path())?;
    let mut shards = Vec::new();
    for a in list {
        let Some(task) = &a.producer else { continue };
        if task.pipeline != pipeline || task.revision != p.revision {
            continue;
        }
        let ControlReply::Lineage(l) = client_call(cluster, &Control::Lineage { id: a.id.clone() })? else {
            continue;
        };
        if l.kind != "eval" {
            continue;
        }
        let got = worker::transfer::download(&session, &cluster.cluster, &a.id, &cache)
            .map_err(|e| anyhow::anyhow!(e))
            .with_context(|| format!("downloading eval output {}", a.id))?;
        let bytes = std::fs::read(&got.path)?;
        if !bytes.starts_with(b"{") {
            continue; // an episode preview
        }
        let shard: EvalShard = serde_json::from_slice(&bytes)
            .with_context(|| format!("eval output {} of {task} is not an eval record", a.id))?;
        if shard.format != EVAL_FORMAT || shard.version != EVAL_VERSION {
            bail!("{task}: eval format {} v{} is not {EVAL_FORMAT} v{EVAL_VERSION}", shard.format, shard.version);
        }
        shards.push(shard);
    }
    let _ = session.close().wait();
    if shards.is_empty() {
        bail!(
            "pipeline `{pipeline}` (revision {}) has no completed `eval` task yet; `g2a status {pipeline}` shows where it is",
            p.revision
        );
    }
    Ok(shards)
}

/// Writes report.md and report.json into `dir`.
pub fn write(report: &Report, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(dir.join("report.md"), report.markdown())?;
    std::fs::write(dir.join("report.json"), serde_json::to_vec_pretty(report)?)?;
    Ok(())
}

/// Runs `g2a report`.
pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    let shards = eval_shards(&a.cluster, &a.pipeline)?;
    let report = Report::from_shards(&a.pipeline, &shards).map_err(|e| anyhow::anyhow!(e))?;
    if let Some(dir) = &a.out {
        write(&report, dir)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.markdown());
    }
    Ok(())
}
