//! The scheduler's records and its interface: settings, tasks and pipelines with their
//! states, the events it takes, its replies, and the changes each event makes.

use std::collections::{BTreeMap, BTreeSet};

use protocol::msg::{Ack, Heartbeat, LeaseReply, Lineage, LogEvent, Report, WorkerInfo};
use protocol::{ArtifactId, Capability, PipelineSpec, TaskId, TaskKey};
use serde::{Deserialize, Serialize};

/// Scheduler settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Executor code version: part of every task key, with the stage's kind and that kind's
    /// output version ([`protocol::spec::executor_version`]).
    pub code_version: String,
    /// First retry delay bound, milliseconds.
    pub backoff_base_ms: u64,
    /// Largest retry delay bound, milliseconds.
    pub backoff_cap_ms: u64,
}

impl Default for Config {
    fn default() -> Self {
        Config { code_version: env!("CARGO_PKG_VERSION").to_string(), backoff_base_ms: 200, backoff_cap_ms: 30_000 }
    }
}

/// Where a task is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum TaskState {
    /// Waiting for its input stages.
    Blocked,
    /// Runnable from `not_before_ms` on.
    Ready {
        /// Backoff end.
        not_before_ms: u64,
    },
    /// Held by a worker.
    Leased {
        /// The worker.
        worker: String,
        /// Lease end unless renewed by a heartbeat.
        deadline_ms: u64,
        /// When the lease was granted.
        #[serde(default)]
        since_ms: u64,
        /// The lease request it answered ([`protocol::msg::LeaseRequest::request`]), 0 for none.
        #[serde(default)]
        request: u64,
    },
    /// Done.
    Completed {
        /// Its artifacts.
        outputs: Vec<ArtifactId>,
        /// Whether they came from the cache.
        cached: bool,
    },
    /// Failed for good (until retry-failed).
    Failed {
        /// The last error.
        error: String,
    },
    /// Cancelled.
    Cancelled,
}

impl TaskState {
    /// Completed, failed or cancelled.
    pub fn is_terminal(&self) -> bool {
        matches!(self, TaskState::Completed { .. } | TaskState::Failed { .. } | TaskState::Cancelled)
    }

    /// A short name for tables and metrics.
    pub fn name(&self) -> &'static str {
        match self {
            TaskState::Blocked => "blocked",
            TaskState::Ready { .. } => "ready",
            TaskState::Leased { .. } => "leased",
            TaskState::Completed { .. } => "completed",
            TaskState::Failed { .. } => "failed",
            TaskState::Cancelled => "cancelled",
        }
    }
}

/// One task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskRec {
    /// Identity.
    pub id: TaskId,
    /// State.
    pub state: TaskState,
    /// Attempts granted so far (the current lease's fencing token).
    pub attempt: u32,
    /// Retries spent (reset by retry-failed).
    pub retries_used: u32,
    /// The last error of any attempt.
    pub last_error: Option<String>,
    /// Cache key, known once the inputs are.
    pub key: Option<TaskKey>,
    /// Input artifacts.
    pub inputs: Vec<ArtifactId>,
    /// The last checkpoint an attempt uploaded; the next attempt resumes from it.
    #[serde(default)]
    pub checkpoint: Option<ArtifactId>,
    /// When the attempt that holds it, or last held it, was leased (milliseconds since the
    /// Unix epoch); none before its first lease, and in records from before it was kept.
    #[serde(default)]
    pub started_ms: Option<u64>,
    /// When it last became completed, failed or cancelled (milliseconds since the Unix
    /// epoch); none while it is not one of those.
    #[serde(default)]
    pub finished_ms: Option<u64>,
    /// The last attempt whose report was accepted: that report sent again (its reply was
    /// lost) is acknowledged as the first was, and not applied twice.
    #[serde(default)]
    pub reported: Option<u32>,
}

impl TaskRec {
    /// Moves it to `state` at `now_ms`, keeping when its attempt started and when it ended.
    pub(crate) fn enter(&mut self, state: TaskState, now_ms: u64) {
        if matches!(state, TaskState::Leased { .. }) {
            self.started_ms = Some(now_ms);
        }
        self.finished_ms = state.is_terminal().then_some(now_ms);
        self.state = state;
    }
}

/// One pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineRec {
    /// The current spec.
    pub spec: PipelineSpec,
    /// Its revision.
    pub revision: u32,
    /// Stride-scheduling pass.
    pub pass: f64,
    /// Stage names in dependency order.
    pub order: Vec<String>,
    /// The executor part of the task keys ([`protocol::spec::executor_version`]) of each
    /// stage, in `spec.stages` order, when the revision was submitted. Empty in records
    /// from before it was kept: those used `code_version/kind`.
    #[serde(default)]
    pub executors: Vec<String>,
}

/// Everything the scheduler persists.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Pipelines by name.
    pub pipelines: BTreeMap<String, PipelineRec>,
    /// Tasks by id.
    #[serde(with = "as_pairs")]
    pub tasks: BTreeMap<TaskId, TaskRec>,
    /// Outputs of completed task keys.
    #[serde(with = "as_pairs")]
    pub cache: BTreeMap<TaskKey, Vec<ArtifactId>>,
    /// Random state for backoff jitter.
    pub rng: u64,
}

/// Maps with structured keys as lists of pairs (JSON keys must be strings).
mod as_pairs {
    use std::collections::BTreeMap;

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<K: Serialize, V: Serialize, S: Serializer>(m: &BTreeMap<K, V>, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(m.iter())
    }

    pub fn deserialize<'de, K: Deserialize<'de> + Ord, V: Deserialize<'de>, D: Deserializer<'de>>(
        d: D,
    ) -> Result<BTreeMap<K, V>, D::Error> {
        Ok(Vec::<(K, V)>::deserialize(d)?.into_iter().collect())
    }
}

/// A live worker (re-learned after a restart, never persisted).
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerRec {
    /// What it can run.
    pub capabilities: BTreeSet<Capability>,
    /// Concurrent tasks.
    pub slots: u32,
    /// What it announced about itself, once it answered.
    pub info: Option<WorkerInfo>,
    /// Why its announcement could not be read (a worker of another gen2act build, say): such
    /// a worker gets no work, and `g2a workers` says why.
    pub problem: Option<String>,
}

/// Inputs of the state machine.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Submit or resubmit a pipeline.
    Submit(PipelineSpec),
    /// A worker's liveliness token appeared.
    WorkerJoined {
        /// Its id.
        worker: String,
        /// Its capabilities.
        capabilities: Vec<Capability>,
        /// Its slots.
        slots: u32,
    },
    /// A joined worker's announcement (capabilities, slots, metrics address...).
    WorkerInfo(WorkerInfo),
    /// A joined worker answered with an announcement this build cannot read.
    WorkerUnreadable {
        /// Its id.
        worker: String,
        /// What is wrong with it, and the fix.
        problem: String,
    },
    /// A worker's liveliness token disappeared.
    WorkerLost {
        /// Its id.
        worker: String,
    },
    /// A worker asks for work.
    LeaseRequest(protocol::msg::LeaseRequest),
    /// Progress of a lease.
    Heartbeat(Heartbeat),
    /// The end of an attempt.
    Report(Report),
    /// Time passes: expire leases.
    Tick,
    /// Cancel a pipeline.
    Cancel(String),
    /// Requeue a pipeline's failed tasks.
    RetryFailed(String),
}

/// The answer to an event.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// A pipeline was accepted.
    Submitted {
        /// Its name.
        pipeline: String,
        /// Its revision.
        revision: u32,
        /// Whether this was the same spec again (nothing changed).
        unchanged: bool,
        /// Tasks served from the cache.
        cached: usize,
    },
    /// The answer to a lease request.
    Lease(LeaseReply),
    /// The answer to a heartbeat or report.
    Ack(Ack),
    /// Done; this many tasks changed.
    Done(usize),
    /// Refused (an unknown pipeline, say).
    Refused(String),
}

/// What an event changed, for the store to persist before the reply is sent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Changes {
    /// Changed tasks.
    pub tasks: BTreeSet<TaskId>,
    /// Changed pipelines.
    pub pipelines: BTreeSet<String>,
    /// New cache entries.
    pub cache: BTreeSet<TaskKey>,
    /// Leases that expired or were lost (for metrics).
    pub requeued: usize,
    /// Stale heartbeats or reports refused (for metrics).
    pub stale: usize,
    /// Lease requests asked again, answered with the lease granted before (for metrics).
    pub regranted: usize,
    /// Reports sent again, acknowledged as the first was and not applied again (for metrics).
    pub duplicate_reports: usize,
    /// Lease requests of a worker that held as many leases as it has slots (for metrics).
    pub at_capacity: usize,
    /// Attempts that failed and were requeued for a retry (for metrics).
    pub retried: usize,
    /// Attempts that ended, as (executor kind, outcome, seconds under lease) (for metrics).
    pub finished: Vec<(String, &'static str, f64)>,
    /// History entries to append to the tasks' logs.
    pub events: Vec<(TaskId, LogEvent)>,
    /// Artifacts registered by completions, with where they came from.
    pub lineage: Vec<Lineage>,
}

impl Changes {
    /// Whether anything must be persisted.
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
            && self.pipelines.is_empty()
            && self.cache.is_empty()
            && self.events.is_empty()
            && self.lineage.is_empty()
    }

    /// Adds the records `later` names to this write: the records are written as they are in
    /// the state after both, and `later`'s history entries and lineage come after these.
    /// (The counters for metrics are not carried: each change's are observed on its own.)
    pub fn absorb(&mut self, later: Changes) {
        self.tasks.extend(later.tasks);
        self.pipelines.extend(later.pipelines);
        self.cache.extend(later.cache);
        self.events.extend(later.events);
        self.lineage.extend(later.lineage);
    }

    pub(crate) fn log(&mut self, task: &TaskId, at_ms: u64, attempt: u32, worker: Option<&str>, text: String) {
        self.events.push((task.clone(), LogEvent { at_ms, attempt, worker: worker.map(str::to_string), text }));
    }
}
