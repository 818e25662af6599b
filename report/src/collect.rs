//! A pipeline's `eval` and `chain` records, gathered through the calls a coordinator answers
//! (status, lineage, logs) and its artifacts' bytes: the one reading of a store that `g2a
//! report` (over the cluster or from a store folder) and the coordinator's web dashboard
//! share, so that they show the same numbers.

use std::collections::BTreeMap;

use protocol::ArtifactId;
use protocol::msg::{Control, ControlReply};
use protocol::records::{CHAIN_FORMAT, CHAIN_VERSION, ChainShard, EVAL_FORMAT, EVAL_VERSION, EvalShard};

use crate::Report;

/// What went wrong while gathering the records.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// A call could not be made (no coordinator answered, say).
    #[error("{0}")]
    Call(Box<dyn std::error::Error + Send + Sync>),
    /// The coordinator refused the call.
    #[error("{0}")]
    Refused(String),
    /// The coordinator answered with another reply than the call's.
    #[error("unexpected reply to a {0} call")]
    Unexpected(&'static str),
    /// The store has no such pipeline.
    #[error("no pipeline named `{0}`")]
    NoPipeline(String),
    /// An output could not be read.
    #[error("reading {kind} output {id}: {source}")]
    Read {
        /// `eval` or `chain`.
        kind: String,
        /// The artifact.
        id: ArtifactId,
        /// Why.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// An output is not a record this build reads.
    #[error("{task}: {message}")]
    Format {
        /// The task that made it.
        task: String,
        /// What is wrong with it.
        message: String,
    },
    /// Nothing to report yet.
    #[error(
        "pipeline `{pipeline}` (revision {revision}) has no completed `eval` or `chain` task yet; `g2a status {pipeline}` shows where it is"
    )]
    Empty {
        /// The pipeline.
        pipeline: String,
        /// Its current revision.
        revision: u32,
    },
    /// The records cannot make a report.
    #[error("{0}")]
    Report(String),
}

/// Where the records are read from: a coordinator's calls and its artifacts.
pub trait Store {
    /// Answers a control call.
    fn call(&self, call: &Control) -> Result<ControlReply, Box<dyn std::error::Error + Send + Sync>>;
    /// An artifact's bytes.
    fn bytes(&self, id: &ArtifactId) -> Result<Vec<u8>, Box<dyn std::error::Error + Send + Sync>>;
}

/// What a pipeline's evaluation produced: the eval shards with the wall time of the attempt
/// that made each (from its lease to its completion, in the task's log), the chain shards,
/// and the previews by artifact id.
#[derive(Debug, Default)]
pub struct Collected {
    /// `eval` outputs.
    pub evals: Vec<(EvalShard, Option<f64>)>,
    /// `chain` outputs.
    pub chains: Vec<ChainShard>,
    /// Animated previews (PNG bytes) by artifact id.
    pub previews: BTreeMap<String, Vec<u8>>,
}

/// Everything the `eval` and `chain` tasks of the current revision of `pipeline` produced,
/// those served from the cache (made by an earlier revision's task) included.
pub fn collect(store: &dyn Store, pipeline: &str) -> Result<Collected, CollectError> {
    let call = |c: &Control| store.call(c).map_err(CollectError::Call);
    let st = match call(&Control::Status { pipeline: Some(pipeline.into()), counts_only: false })? {
        ControlReply::Status(st) => st,
        ControlReply::Refused(m) => return Err(CollectError::Refused(m)),
        _ => return Err(CollectError::Unexpected("status")),
    };
    let Some(p) = st.pipelines.first() else { return Err(CollectError::NoPipeline(pipeline.into())) };
    let mut out = Collected::default();
    let outputs = p.tasks.iter().filter(|t| t.state == "completed").flat_map(|t| &t.outputs);
    for id in outputs {
        let ControlReply::Lineage(l) = call(&Control::Lineage { id: id.clone() })? else {
            continue;
        };
        if l.kind != "eval" && l.kind != "chain" {
            continue;
        }
        // The task that made it: this revision's, or the earlier one a cached task reuses.
        let task = l.task.to_string();
        let bytes =
            store.bytes(id).map_err(|source| CollectError::Read { kind: l.kind.clone(), id: id.clone(), source })?;
        if !bytes.starts_with(b"{") {
            out.previews.insert(id.to_string(), bytes);
            continue;
        }
        let format = |message: String| CollectError::Format { task: task.clone(), message };
        if l.kind == "chain" {
            let shard: ChainShard = serde_json::from_slice(&bytes)
                .map_err(|e| format(format!("chain output {id} is not a chain record: {e}")))?;
            // As eval records: older versions read with the fields they lack left empty.
            if shard.format != CHAIN_FORMAT || !(1..=CHAIN_VERSION).contains(&shard.version) {
                return Err(format(format!(
                    "chain format {} v{} is not {CHAIN_FORMAT} v1 to v{CHAIN_VERSION} (a newer version: report with the g2a that wrote it)",
                    shard.format, shard.version
                )));
            }
            out.chains.push(shard);
            continue;
        }
        let shard: EvalShard = serde_json::from_slice(&bytes)
            .map_err(|e| format(format!("eval output {id} is not an eval record: {e}")))?;
        if shard.format != EVAL_FORMAT {
            return Err(format(format!("eval format {} is not {EVAL_FORMAT}", shard.format)));
        }
        // Older records read as this version's with the fields they lack left empty; a newer
        // one has fields this build would drop.
        if !(1..=EVAL_VERSION).contains(&shard.version) {
            return Err(format(format!(
                "eval records v{} are newer than this g2a reads (v1 to v{EVAL_VERSION}); report with the g2a that wrote them",
                shard.version
            )));
        }
        let task_wall = match call(&Control::Logs { task: l.task.clone() })? {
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
        return Err(CollectError::Empty { pipeline: pipeline.into(), revision: p.revision });
    }
    Ok(out)
}

impl Collected {
    /// The report of what was collected, with the share of the eval tasks' time spent
    /// outside rollouts.
    pub fn report(&self, pipeline: &str) -> Result<Report, CollectError> {
        let records: Vec<EvalShard> = self.evals.iter().map(|(s, _)| s.clone()).collect();
        let mut report = Report::from_shards(pipeline, &records, &self.chains).map_err(CollectError::Report)?;
        let walls: Option<Vec<f64>> = self.evals.iter().map(|(_, w)| *w).collect();
        if let Some(walls) = walls {
            let total: f64 = walls.iter().sum();
            if total > 0.0 {
                report.timing.outside_rollouts = Some((1.0 - report.timing.wall_s / total).clamp(0.0, 1.0));
            }
        }
        Ok(report)
    }
}
