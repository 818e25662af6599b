//! Messages between workers, clients and the coordinator, their versioned wire encoding,
//! and the key expressions they travel on.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::ids::{ArtifactId, TaskId};
use crate::spec::{Capability, PipelineSpec, StageSpec};

/// Version of the wire encoding; a message of another version is refused.
pub const WIRE_VERSION: u32 = 1;

/// Key expressions, all under `g2a/<cluster>/`.
pub mod keys {
    /// Queryable: lease requests.
    pub fn lease(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/lease")
    }
    /// Queryable: heartbeats.
    pub fn heartbeat(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/heartbeat")
    }
    /// Queryable: completions and failures.
    pub fn report(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/report")
    }
    /// Queryable: client calls (submit, cancel, retry, status).
    pub fn control(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/control")
    }
    /// Liveliness token of a worker.
    pub fn worker(cluster: &str, worker: &str) -> String {
        format!("g2a/{cluster}/workers/{worker}")
    }
    /// Every worker's liveliness token.
    pub fn workers(cluster: &str) -> String {
        format!("g2a/{cluster}/workers/*")
    }
    /// Queryable: artifact uploads.
    pub fn blob_put(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/blob/put")
    }
    /// Queryable: artifact downloads.
    pub fn blob_get(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/blob/get")
    }
}

/// Errors of the wire encoding.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    /// Not a message at all.
    #[error("malformed message: {0}")]
    Malformed(String),
    /// A message from another version of gen2act.
    #[error(
        "message has wire version {got}, this build speaks {WIRE_VERSION}; run the same gen2act version on every host"
    )]
    Version {
        /// The version found.
        got: u32,
    },
}

#[derive(Serialize, Deserialize)]
struct Envelope<T> {
    v: u32,
    body: T,
}

/// Encodes a message with the wire version.
pub fn encode<T: Serialize>(body: &T) -> Vec<u8> {
    serde_json::to_vec(&Envelope { v: WIRE_VERSION, body }).unwrap_or_default()
}

/// Decodes a message, refusing other versions.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    #[derive(Deserialize)]
    struct Version {
        v: u32,
    }
    let v: Version = serde_json::from_slice(bytes).map_err(|e| WireError::Malformed(e.to_string()))?;
    if v.v != WIRE_VERSION {
        return Err(WireError::Version { got: v.v });
    }
    let env: Envelope<T> = serde_json::from_slice(bytes).map_err(|e| WireError::Malformed(e.to_string()))?;
    Ok(env.body)
}

/// A worker asks for work.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeaseRequest {
    /// The worker's id.
    pub worker: String,
    /// What it can run.
    pub capabilities: Vec<Capability>,
    /// Free slots.
    pub slots: u32,
}

/// A lease: the right to run one attempt of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lease {
    /// The task.
    pub task: TaskId,
    /// The attempt (fencing token).
    pub attempt: u32,
    /// The stage spec the task runs.
    pub stage: StageSpec,
    /// Total shards of the stage.
    pub shards: u32,
    /// Input artifacts (outputs of the input stages).
    pub inputs: Vec<ArtifactId>,
    /// Heartbeat at least this often, milliseconds.
    pub heartbeat_ms: u64,
}

/// The coordinator's answer to a lease request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LeaseReply {
    /// Run this.
    Granted(Box<Lease>),
    /// Nothing to do now; ask again later.
    NoWork,
}

/// Progress of a leased task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// The worker.
    pub worker: String,
    /// The task.
    pub task: TaskId,
    /// The attempt the worker holds.
    pub attempt: u32,
    /// Done share, 0 to 1.
    pub progress: f64,
    /// A free-form status line (step, losses, samples/s...).
    pub message: String,
}

/// The end of an attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Outcome {
    /// The task produced these artifacts (already uploaded).
    Completed(Vec<ArtifactId>),
    /// The attempt failed with this error.
    Failed(String),
}

/// A worker reports an attempt's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The worker.
    pub worker: String,
    /// The task.
    pub task: TaskId,
    /// The attempt.
    pub attempt: u32,
    /// What happened.
    pub outcome: Outcome,
}

/// The coordinator's answer to a heartbeat or report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Ack {
    /// Accepted.
    Ok,
    /// Refused: a stale attempt, an unknown task, or a lease this worker does not hold.
    Refused(String),
}

/// Client calls; mutating ones carry the cluster token.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// Submit (or resubmit) a pipeline.
    Submit {
        /// Cluster token.
        token: String,
        /// The spec.
        spec: PipelineSpec,
    },
    /// Cancel a pipeline's unfinished tasks.
    Cancel {
        /// Cluster token.
        token: String,
        /// Pipeline name.
        pipeline: String,
    },
    /// Requeue a pipeline's failed tasks.
    RetryFailed {
        /// Cluster token.
        token: String,
        /// Pipeline name.
        pipeline: String,
    },
    /// Read-only status.
    Status {
        /// One pipeline, or all.
        pipeline: Option<String>,
    },
    /// The live workers and their leases.
    Workers,
    /// The stored artifacts.
    Artifacts,
    /// Remove the artifacts nothing references.
    ArtifactGc {
        /// Cluster token.
        token: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_round_trip_and_version_check() {
        let req = LeaseRequest { worker: "w1".into(), capabilities: vec![Capability::Sim], slots: 2 };
        let bytes = encode(&req);
        assert_eq!(decode::<LeaseRequest>(&bytes), Ok(req));
        let other = String::from_utf8(bytes).expect("utf8").replace("\"v\":1", "\"v\":7");
        assert_eq!(decode::<LeaseRequest>(other.as_bytes()), Err(WireError::Version { got: 7 }));
        assert!(matches!(decode::<LeaseRequest>(b"nope"), Err(WireError::Malformed(_))));
    }

    #[test]
    fn keys_live_under_the_cluster() {
        assert_eq!(keys::lease("c1"), "g2a/c1/coord/lease");
        assert_eq!(keys::worker("c1", "w"), "g2a/c1/workers/w");
    }
}

/// The coordinator's answer to a client call.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ControlReply {
    /// Done, with a human-readable line.
    Ok(String),
    /// Refused (a wrong token, an unknown pipeline, a bad spec).
    Refused(String),
    /// The status asked for.
    Status(StatusView),
    /// Live workers: (id, leases held), sorted.
    Workers(Vec<(String, usize)>),
    /// Stored artifacts: (id, size in bytes), sorted.
    Artifacts(Vec<(ArtifactId, u64)>),
}

/// One task as `g2a status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskView {
    /// The task.
    pub task: TaskId,
    /// State name.
    pub state: String,
    /// Attempts so far.
    pub attempt: u32,
    /// Worker holding it, if leased.
    pub worker: Option<String>,
    /// Last error, if any.
    pub error: Option<String>,
    /// Whether its outputs came from the cache.
    pub cached: bool,
    /// Progress last reported by the worker holding it (0 to 1), if leased.
    pub progress: Option<f64>,
}

/// One pipeline as `g2a status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineView {
    /// Name.
    pub name: String,
    /// Revision.
    pub revision: u32,
    /// Task counts by state name.
    pub counts: std::collections::BTreeMap<String, usize>,
    /// Why runnable tasks wait, if they do.
    pub waiting: Vec<String>,
    /// Its tasks (current revision).
    pub tasks: Vec<TaskView>,
}

/// The cluster's status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusView {
    /// Pipelines, sorted by name.
    pub pipelines: Vec<PipelineView>,
    /// Live workers, sorted.
    pub workers: Vec<String>,
}

/// Encodes a blob upload: a JSON header line, then the raw bytes.
pub fn encode_blob(id: &ArtifactId, bytes: &[u8]) -> Vec<u8> {
    let mut out = encode(id);
    out.push(b'\n');
    out.extend_from_slice(bytes);
    out
}

/// Decodes a blob upload.
pub fn decode_blob(payload: &[u8]) -> Result<(ArtifactId, &[u8]), WireError> {
    let nl = payload.iter().position(|&b| b == b'\n').ok_or_else(|| WireError::Malformed("no blob header".into()))?;
    let id: ArtifactId = decode(&payload[..nl])?;
    Ok((id, &payload[nl + 1..]))
}
