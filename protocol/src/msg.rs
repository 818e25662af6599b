//! Messages between workers, clients and the coordinator, their versioned wire encoding,
//! and the key expressions they travel on.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::auth::{LeaseSecret, Token};
use crate::ids::{ArtifactId, TaskId};
use crate::spec::{Capability, PipelineSpec, StageSpec};

/// Version of the wire encoding; a message of another version is refused. 3: the envelope
/// carries the executor kinds' output versions ([`kinds_stamp`]). 4: a failed attempt's
/// outcome carries its [`FailureKind`]. 5: calls carry proofs ([`crate::auth`]): lease
/// requests, uploads and client calls the cluster token, heartbeats, reports and a lease's
/// uploads the lease's secret. 6: a lease request carries its request id and the worker's
/// slot count, and a request asked again gets the lease it was granted. 7: a lease request
/// is granted up to its `slots` leases at once, and a report call carries several reports.
pub const WIRE_VERSION: u32 = 7;

/// The executor kinds' output versions as every message carries them (`chain=4,eval=4,...`, from
/// [`crate::spec::KIND_VERSIONS`]). A task key names the output version of its kind, so a
/// worker of a build whose kinds make other outputs would store them under this build's keys:
/// a message with another stamp is refused, like one of another wire version. A message
/// without one (an external video generator's, which runs no kind) is read.
pub fn kinds_stamp() -> &'static str {
    static STAMP: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
        let mut kinds: Vec<String> = crate::spec::KIND_VERSIONS.iter().map(|(k, v)| format!("{k}={v}")).collect();
        kinds.sort();
        kinds.join(",")
    });
    &STAMP
}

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
    /// Queryable: completions and failures ([`super::ReportCall`], framed with the bytes of
    /// its inline outputs; answered with a [`super::ReportReply`]).
    pub fn report(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/report")
    }
    /// Publication: tasks became runnable (a submission, a requeue, a stage's inputs done);
    /// idle workers ask for leases at once instead of at their next poll. Empty payload.
    pub fn ready(cluster: &str) -> String {
        format!("g2a/{cluster}/coord/ready")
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
    /// Queryable of a worker: what it is ([`super::WorkerInfo`]), asked when its token appears.
    pub fn worker_info(cluster: &str, worker: &str) -> String {
        format!("g2a/{cluster}/worker-info/{worker}")
    }
    /// Queryable of an external video generator (see [`super::GenerateRequest`]).
    pub fn generator(cluster: &str, generator: &str) -> String {
        format!("g2a/{cluster}/generators/{generator}")
    }
    /// Queryable of a policy server (see [`super::PolicyCall`]).
    pub fn policy_server(cluster: &str, name: &str) -> String {
        format!("g2a/{cluster}/policy/{name}")
    }
}

/// What a rollout sends a policy server (with [`encode_with_bytes`]): a call and the cluster
/// token, without which the server neither loads a checkpoint nor computes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyRequest {
    /// The cluster token.
    pub token: Token,
    /// The call.
    pub call: PolicyCall,
}

/// A call to a policy server: rollouts on sim workers ask a policy served elsewhere (one
/// accelerator host for many CPU hosts) for their actions. Sent in a [`PolicyRequest`]; the
/// bytes are `frames` RGB images of `size` x `size`, back to back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "call", rename_all = "snake_case")]
pub enum PolicyCall {
    /// Starts an episode: the server loads `checkpoint` (fetching it from the cluster's
    /// artifacts if it must) and conditions it on the episode's generated video (the bytes,
    /// at the policy's image size) or instruction.
    Begin {
        /// The caller's episode id, unique across callers.
        episode: String,
        /// The policy checkpoint's artifact id.
        checkpoint: ArtifactId,
        /// The language instruction.
        instruction: String,
        /// Video frames in the bytes.
        frames: u32,
        /// Their side, pixels.
        size: u32,
    },
    /// The next action chunk from the episode's last robot frames (the bytes).
    Act {
        /// The episode.
        episode: String,
        /// Frames in the bytes.
        frames: u32,
        /// Their side, pixels.
        size: u32,
    },
    /// The episode is over; the server forgets it.
    End {
        /// The episode.
        episode: String,
    },
}

impl PolicyCall {
    /// The episode the call is about.
    pub fn episode(&self) -> &str {
        match self {
            PolicyCall::Begin { episode, .. } | PolicyCall::Act { episode, .. } | PolicyCall::End { episode } => {
                episode
            }
        }
    }
}

/// A policy server's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "answer", rename_all = "snake_case")]
pub enum PolicyAnswer {
    /// The episode is conditioned; `Act` calls may follow.
    Ready {
        /// The episode.
        episode: String,
        /// The policy's variant.
        variant: String,
    },
    /// An action chunk.
    Actions {
        /// The episode.
        episode: String,
        /// The chunk, in order.
        actions: Vec<crate::Action>,
        /// How many episodes the server computed in the same batch.
        batch: u32,
    },
    /// The episode is forgotten.
    Ended {
        /// The episode.
        episode: String,
    },
    /// The call cannot be served.
    Refused {
        /// The episode.
        episode: String,
        /// Why, and what to do.
        reason: String,
    },
}

/// Largest artifact chunk on the wire: a few MiB keeps every Zenoh message far below its
/// limits and lets a transfer resume from the last good chunk.
pub const CHUNK_BYTES: u64 = 4 << 20;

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
    /// A message from a build whose executor kinds make other outputs.
    #[error(
        "message from a build whose executor kinds are at {got}, this build's are at {}: their outputs differ under the same task keys; run the same gen2act version on every host",
        kinds_stamp()
    )]
    Kinds {
        /// The stamp found.
        got: String,
    },
}

#[derive(Serialize)]
struct Envelope<'a, T> {
    v: u32,
    kinds: &'a str,
    body: T,
}

/// Encodes a message with the wire version and the kinds' stamp.
pub fn encode<T: Serialize>(body: &T) -> Vec<u8> {
    serde_json::to_vec(&Envelope { v: WIRE_VERSION, kinds: kinds_stamp(), body }).unwrap_or_default()
}

/// Decodes a message, refusing other wire versions and other kinds' stamps.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    #[derive(Deserialize)]
    struct Version {
        v: u32,
        kinds: Option<String>,
    }
    let v: Version = serde_json::from_slice(bytes).map_err(|e| WireError::Malformed(e.to_string()))?;
    if v.v != WIRE_VERSION {
        return Err(WireError::Version { got: v.v });
    }
    if let Some(kinds) = v.kinds.filter(|k| k != kinds_stamp()) {
        return Err(WireError::Kinds { got: kinds });
    }
    #[derive(Deserialize)]
    struct Body<T> {
        body: T,
    }
    let env: Body<T> = serde_json::from_slice(bytes).map_err(|e| WireError::Malformed(e.to_string()))?;
    Ok(env.body)
}

/// A worker asks for work.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LeaseRequest {
    /// The worker's id.
    pub worker: String,
    /// What it can run.
    pub capabilities: Vec<Capability>,
    /// How many leases it asks for: its free slots, and the prefetch it may hold (at most
    /// [`MAX_LEASES_PER_REQUEST`] are granted at once).
    pub slots: u32,
    /// The cluster token: only the cluster's own workers get work.
    pub token: Token,
    /// The request's id, unique among the worker's requests and the same when it asks again
    /// after a lost reply: the coordinator answers such a request with the lease it granted
    /// it, so a lost reply costs no attempt. 0: none (every request is new).
    #[serde(default)]
    pub request: u64,
    /// The most leases the worker holds at once (its slots and prefetch); a request beyond
    /// it gets no work, one near it fewer leases than it asked for. 0: no bound.
    #[serde(default)]
    pub capacity: u32,
}

/// A lease: the right to run one attempt of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lease {
    /// The task.
    pub task: TaskId,
    /// The attempt (fencing token).
    pub attempt: u32,
    /// The lease's secret, which this attempt's heartbeats, uploads and report carry.
    pub secret: LeaseSecret,
    /// The stage spec the task runs.
    pub stage: StageSpec,
    /// Total shards of the stage.
    pub shards: u32,
    /// Input artifacts (outputs of the input stages).
    pub inputs: Vec<ArtifactId>,
    /// Heartbeat at least this often, milliseconds.
    pub heartbeat_ms: u64,
    /// The last checkpoint an earlier attempt left, to resume from.
    #[serde(default)]
    pub checkpoint: Option<ArtifactId>,
    /// The inputs by the task that made them, in stage then shard order (`inputs` is their
    /// concatenation).
    #[serde(default)]
    pub input_groups: Vec<InputGroup>,
}

/// The outputs of one task of an input stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputGroup {
    /// The input stage.
    pub stage: String,
    /// Its executor kind.
    pub kind: String,
    /// The shard.
    pub shard: u32,
    /// Its outputs, in the order it reported them.
    pub outputs: Vec<ArtifactId>,
}

/// The most leases one request is granted, and the most reports one call carries.
pub const MAX_LEASES_PER_REQUEST: u32 = 64;

/// The coordinator's answer to a lease request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LeaseReply {
    /// Run these: one or more, at most the request's `slots`.
    Granted(Vec<Lease>),
    /// Nothing to do now; ask again later.
    NoWork,
    /// This worker gets no work (a wrong cluster token), and why.
    Refused(String),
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
    /// The lease's secret.
    pub secret: LeaseSecret,
    /// Done share, 0 to 1.
    pub progress: f64,
    /// A free-form status line (step, losses, samples/s...).
    pub message: String,
    /// A checkpoint (already uploaded) that a later attempt may resume from.
    #[serde(default)]
    pub checkpoint: Option<ArtifactId>,
}

/// The end of an attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Outcome {
    /// The task produced these artifacts (already uploaded).
    Completed(Vec<ArtifactId>),
    /// The attempt failed.
    Failed {
        /// What kind of failure: the scheduler decides on it whether to retry.
        kind: FailureKind,
        /// The error, for people.
        error: String,
    },
}

impl Outcome {
    /// A failure of `kind`.
    pub fn failed(kind: FailureKind, error: impl Into<String>) -> Self {
        Outcome::Failed { kind, error: error.into() }
    }
}

/// Why an attempt failed. The scheduler retries every kind but [`FailureKind::BadInput`]:
/// another attempt at the same inputs and parameters would fail the same way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureKind {
    /// The task's inputs or parameters are wrong in a way any worker would find: a malformed
    /// artifact, a checkpoint of another action space, a value out of range. Not retried.
    BadInput,
    /// This worker cannot run the task (no executor of its kind, a build that predates a
    /// parameter): another worker may.
    Worker,
    /// A call or a transfer over the network failed, or the lease was lost.
    Transport,
    /// A file or the store could not be read or written.
    Storage,
    /// The executor failed otherwise (an error of its own, a panic).
    Executor,
}

impl FailureKind {
    /// Whether another attempt may succeed.
    pub fn retryable(self) -> bool {
        self != FailureKind::BadInput
    }

    /// Its name, as the task log writes it.
    pub fn as_str(self) -> &'static str {
        match self {
            FailureKind::BadInput => "bad input",
            FailureKind::Worker => "worker",
            FailureKind::Transport => "transport",
            FailureKind::Storage => "storage",
            FailureKind::Executor => "executor",
        }
    }
}

/// An error that knows its [`FailureKind`]: the library errors an executor meets (the
/// simulator's, the trainer's) say which kind they are where they arise, so the worker
/// reports them with it and the scheduler retries on it.
pub trait Classified: std::fmt::Display {
    /// What kind of failure it is.
    fn kind(&self) -> FailureKind;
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
    /// The lease's secret.
    pub secret: LeaseSecret,
    /// What happened.
    pub outcome: Outcome,
    /// The attempt's last log lines (its progress messages and error), oldest first.
    #[serde(default)]
    pub log: Vec<String>,
}

/// Outputs up to this size travel inside their task's report instead of being uploaded
/// first: one round trip less for the small outputs most tasks end with.
pub const INLINE_OUTPUT_BYTES: u64 = 64 << 10;
/// At most this many bytes of outputs ride in one report; the rest are uploaded.
pub const INLINE_REPORT_BYTES: u64 = 256 << 10;

/// An output whose bytes follow the report's header (see [`encode_with_bytes`]), in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InlineOutput {
    /// Its id (the hash of its bytes; the coordinator checks it).
    pub id: ArtifactId,
    /// Its length in bytes.
    pub len: u64,
}

/// One attempt's report in a [`ReportCall`], with the small outputs whose bytes follow the
/// call's header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportItem {
    /// The attempt's outcome.
    pub report: Report,
    /// Outputs whose bytes follow the header, in order, after those of the reports before.
    #[serde(default)]
    pub inline: Vec<InlineOutput>,
}

/// What a worker sends on [`keys::report`]: one or more reports (at most
/// [`MAX_LEASES_PER_REQUEST`]), the bytes of their small outputs (stored before a report is
/// judged, so a completion never names a missing output), and optionally the next lease
/// request, answered in the same round trip and the same commit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportCall {
    /// The attempts' outcomes.
    pub reports: Vec<ReportItem>,
    /// Asks for the next tasks at once.
    #[serde(default)]
    pub next: Option<LeaseRequest>,
}

/// The coordinator's answer to a [`ReportCall`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportReply {
    /// Whether each report was accepted, in the call's order.
    pub acks: Vec<Ack>,
    /// The answer to `next`, when it was asked.
    #[serde(default)]
    pub next: Option<LeaseReply>,
}

/// What a worker is, as it answers on [`keys::worker_info`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerInfo {
    /// The worker's id.
    pub worker: String,
    /// What it can run.
    pub capabilities: Vec<Capability>,
    /// Concurrent tasks.
    pub slots: u32,
    /// GPUs it has.
    pub gpus: u32,
    /// Where its Prometheus `/metrics` is served (`host:port`), if anywhere.
    pub metrics_addr: Option<String>,
    /// Its gen2act version.
    pub version: String,
    /// The executor kinds it runs, sorted.
    pub kinds: Vec<String>,
}

/// Asks the coordinator for one chunk of an artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlobGet {
    /// The artifact.
    pub id: ArtifactId,
    /// First byte.
    pub offset: u64,
    /// At most this many bytes.
    pub len: u64,
    /// The cluster token (not needed where the coordinator serves reads openly).
    #[serde(default)]
    pub token: Token,
}

/// The header of a chunk reply; the chunk's bytes follow it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BlobChunk {
    /// Bytes from `offset` of an artifact of `total` bytes.
    Data {
        /// First byte of this chunk.
        offset: u64,
        /// The artifact's size.
        total: u64,
    },
    /// The artifact cannot be served.
    Error(String),
}

/// The header of one uploaded chunk; the chunk's bytes follow it. The coordinator keeps
/// the chunks of a partial upload, checks the whole against `id` when the last arrives,
/// and only then stores it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlobPut {
    /// Names this upload among concurrent uploads of the same artifact.
    pub upload: String,
    /// The artifact (its content hash).
    pub id: ArtifactId,
    /// First byte of this chunk.
    pub offset: u64,
    /// The artifact's size.
    pub total: u64,
    /// What entitles the caller to upload.
    pub grant: UploadGrant,
}

/// What entitles a caller to upload: a lease it holds (a worker's outputs and checkpoints),
/// or the cluster token (a client's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum UploadGrant {
    /// The lease the upload belongs to.
    Lease {
        /// The worker holding it.
        worker: String,
        /// Its task.
        task: TaskId,
        /// Its attempt.
        attempt: u32,
        /// Its secret.
        secret: LeaseSecret,
    },
    /// The cluster token.
    Token(Token),
}

/// The coordinator's answer to an uploaded chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BlobPutReply {
    /// Send the chunk that starts at this byte next.
    Need(u64),
    /// The artifact is whole, checked and stored.
    Stored,
    /// Refused: the whole did not hash to the id, or a chunk does not fit.
    Refused(String),
}

/// An external video generator's request: a [`GenerateRequest`] line, then the first
/// frame as PNG bytes, as the payload of a Zenoh query on [`keys::generator`].
///
/// The generator answers with several replies (the caller queries without consolidation):
/// first a [`GenerateReply::Accepted`] (or [`GenerateReply::Refused`]) line, then one reply
/// per frame, a [`GenerateReply::Frame`] line followed by that frame's PNG bytes, in any
/// order. Frames are `width` x `height` RGB; frame 0 is the first frame as generated. See
/// `docs/cluster.md`, "External video generator", and `examples/video_server.rs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerateRequest {
    /// The caller's request id (echoed back in every reply).
    pub request: String,
    /// The prompt, "A person {task}, static camera".
    pub prompt: String,
    /// Seed of the generation.
    pub seed: u64,
    /// Frames wanted, the first frame included.
    pub frames: u32,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Frame rate of the video, frames per second.
    pub fps: f64,
}

/// One reply of an external video generator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum GenerateReply {
    /// The request is served: `frames` frame replies follow.
    Accepted {
        /// The request id.
        request: String,
        /// The generator's id and version (recorded with the video, part of its cache key).
        generator: String,
        /// Frames that follow.
        frames: u32,
    },
    /// One frame; its PNG bytes follow the line.
    Frame {
        /// The request id.
        request: String,
        /// The frame's index, from 0.
        index: u32,
    },
    /// The request cannot be served, and why.
    Refused {
        /// The request id.
        request: String,
        /// Why.
        reason: String,
    },
}

/// The coordinator's answer to a heartbeat or report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Ack {
    /// Accepted.
    Ok,
    /// Refused: a stale attempt, an unknown task, or a lease this worker does not hold.
    Refused(String),
}

/// What a client sends on [`keys::control`]: a call and the cluster token, which mutating
/// calls always need and read-only ones need where the coordinator does not serve reads
/// openly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlCall {
    /// The cluster token (empty for none).
    #[serde(default)]
    pub token: Token,
    /// The call.
    pub call: Control,
}

/// Client calls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// Submit (or resubmit) a pipeline.
    Submit {
        /// The spec.
        spec: PipelineSpec,
    },
    /// Cancel a pipeline's unfinished tasks.
    Cancel {
        /// Pipeline name.
        pipeline: String,
    },
    /// Requeue a pipeline's failed tasks.
    RetryFailed {
        /// Pipeline name.
        pipeline: String,
    },
    /// Read-only status.
    Status {
        /// One pipeline, or all.
        pipeline: Option<String>,
        /// Only each pipeline's counts by state and why its tasks wait, without the task
        /// rows (what a progress poll needs, at a cost that does not grow with the tasks).
        #[serde(default)]
        counts_only: bool,
    },
    /// The live workers and their leases.
    Workers,
    /// The stored artifacts.
    Artifacts,
    /// Remove the artifacts nothing references.
    ArtifactGc,
    /// A task's history: attempts, workers, errors, the attempts' log lines.
    Logs {
        /// The task.
        task: TaskId,
    },
    /// Which task (and inputs) made an artifact.
    Lineage {
        /// The artifact.
        id: ArtifactId,
    },
}

impl Control {
    /// Whether the call changes the cluster (and so always needs the token).
    pub fn mutates(&self) -> bool {
        matches!(
            self,
            Control::Submit { .. } | Control::Cancel { .. } | Control::RetryFailed { .. } | Control::ArtifactGc
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_round_trip_and_version_check() {
        let req = LeaseRequest {
            worker: "w1".into(),
            capabilities: vec![Capability::Sim],
            slots: 2,
            token: Token::new("t0123456"),
            ..Default::default()
        };
        let bytes = encode(&req);
        assert_eq!(decode::<LeaseRequest>(&bytes), Ok(req.clone()));
        let text = String::from_utf8(bytes).expect("utf8");
        let other = text.replace(&format!("\"v\":{WIRE_VERSION}"), &format!("\"v\":{}", WIRE_VERSION + 1));
        assert_eq!(decode::<LeaseRequest>(other.as_bytes()), Err(WireError::Version { got: WIRE_VERSION + 1 }));
        // A build whose kinds make other outputs (an eval kind a version behind, say).
        assert!(kinds_stamp().contains("eval="), "{}", kinds_stamp());
        let older = text.replace(kinds_stamp(), "chain=2,eval=2");
        let err = decode::<LeaseRequest>(older.as_bytes()).expect_err("another kinds stamp");
        assert_eq!(err, WireError::Kinds { got: "chain=2,eval=2".into() });
        assert!(err.to_string().contains("chain=2,eval=2") && err.to_string().contains(kinds_stamp()), "{err}");
        // An external video generator's message has no stamp and is read.
        let bare = format!(
            "{{\"v\":{WIRE_VERSION},\"body\":{{\"worker\":\"w1\",\"capabilities\":[\"sim\"],\"slots\":2,\"token\":\"t0123456\"}}}}"
        );
        assert_eq!(decode::<LeaseRequest>(bare.as_bytes()), Ok(req));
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
    /// Live workers, sorted by id.
    Workers(Vec<WorkerView>),
    /// Stored artifacts, sorted by id.
    Artifacts(Vec<ArtifactView>),
    /// A task's history.
    Logs(TaskLog),
    /// An artifact's lineage.
    Lineage(Lineage),
}

/// A live worker as `g2a workers` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerView {
    /// What it announced when it joined (capabilities, slots, metrics address...).
    pub info: WorkerInfo,
    /// Tasks it holds now.
    pub leases: usize,
    /// Why it gets no work, when the coordinator could not read its announcement (a worker of
    /// another gen2act build, say).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<String>,
}

/// One stored artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArtifactView {
    /// Its id.
    pub id: ArtifactId,
    /// Its size.
    pub size_bytes: u64,
    /// The task that made it, when known.
    pub producer: Option<TaskId>,
}

/// Where an artifact came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// The artifact.
    pub id: ArtifactId,
    /// The task that made it.
    pub task: TaskId,
    /// The stage's executor kind.
    pub kind: String,
    /// The attempt that made it.
    pub attempt: u32,
    /// The task's input artifacts.
    pub inputs: Vec<ArtifactId>,
    /// When it was registered, milliseconds since the Unix epoch.
    pub at_ms: u64,
}

/// One entry of a task's history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogEvent {
    /// When, milliseconds since the Unix epoch.
    pub at_ms: u64,
    /// The attempt it concerns.
    pub attempt: u32,
    /// The worker, where one was involved.
    pub worker: Option<String>,
    /// What happened, or a log line of the attempt.
    pub text: String,
}

/// A task's history as `g2a logs` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskLog {
    /// The task.
    pub task: TaskId,
    /// Its state now.
    pub state: String,
    /// Its current attempt.
    pub attempt: u32,
    /// The last status line of the running attempt, if one runs.
    pub live: Option<String>,
    /// The history, oldest first.
    pub events: Vec<LogEvent>,
}

/// One task as `g2a status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskView {
    /// The task's id in the form `g2a logs` takes and the status table prints
    /// (`pipeline@revision/stage/shard`), for scripts; empty from coordinators that predate it.
    #[serde(default)]
    pub name: String,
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
    /// Its outputs once completed; for a task served from the cache, the cache entry's
    /// (artifacts that an earlier revision's task produced).
    #[serde(default)]
    pub outputs: Vec<ArtifactId>,
    /// Progress last reported by the worker holding it (0 to 1), if leased.
    pub progress: Option<f64>,
    /// When the attempt that holds it, or last held it, was leased, milliseconds since the
    /// Unix epoch by the coordinator's clock; none for a task never leased (one served from
    /// the cache) and from coordinators that predate it.
    #[serde(default)]
    pub started_ms: Option<u64>,
    /// When it became completed, failed or cancelled, milliseconds since the Unix epoch by
    /// the coordinator's clock; none while it is not one of those.
    #[serde(default)]
    pub finished_ms: Option<u64>,
}

impl TaskView {
    /// How long its last attempt ran, milliseconds: from its lease to its end, or to `now_ms`
    /// while it is leased; none for a task that was never leased, or that ended without its
    /// attempt (cancelled while waiting, served from the cache).
    pub fn ran_ms(&self, now_ms: u64) -> Option<u64> {
        let start = self.started_ms?;
        let end = match self.finished_ms {
            Some(end) => end,
            None if self.state == "leased" => now_ms,
            None => return None,
        };
        (end >= start).then(|| end - start)
    }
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

/// True for a pipeline whose every task is completed, failed or cancelled.
pub fn pipeline_finished(p: &PipelineView) -> bool {
    p.counts.keys().all(|s| matches!(s.as_str(), "completed" | "failed" | "cancelled"))
}

/// Encodes a message followed by raw bytes: a JSON header line, then the bytes.
pub fn encode_with_bytes<T: Serialize>(header: &T, bytes: &[u8]) -> Vec<u8> {
    let mut out = encode(header);
    out.push(b'\n');
    out.extend_from_slice(bytes);
    out
}

/// Decodes a header line and the raw bytes after it.
pub fn decode_with_bytes<T: DeserializeOwned>(payload: &[u8]) -> Result<(T, &[u8]), WireError> {
    let nl = payload.iter().position(|&b| b == b'\n').ok_or_else(|| WireError::Malformed("no header line".into()))?;
    let header: T = decode(&payload[..nl])?;
    Ok((header, &payload[nl + 1..]))
}
