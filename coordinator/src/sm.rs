//! The scheduler as a pure state machine: events in, a reply and the set of changed
//! records out. No I/O and no clock: time arrives with every event.
//!
//! Promises (each has a test): every lease is (task, attempt) and only the current attempt's
//! heartbeats and reports are accepted (fencing); attempts only grow; a lost worker or an
//! expired lease requeues its task with exponential backoff and full jitter until the
//! stage's retry limit, then the task fails with its last error; a stage starts when its
//! inputs are complete, and a failed stage fails its dependents; a task whose key (spec,
//! inputs, executor version) was completed before is served from the cache; pipelines share
//! the fleet by stride scheduling on their priorities; cancel, retry-failed and resubmission
//! are idempotent.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use protocol::msg::{Ack, FailureKind, Heartbeat, Lease, LeaseReply, Lineage, LogEvent, Outcome, Report, WorkerInfo};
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
}

impl TaskRec {
    /// Moves it to `state` at `now_ms`, keeping when its attempt started and when it ended.
    fn enter(&mut self, state: TaskState, now_ms: u64) {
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

    fn log(&mut self, task: &TaskId, at_ms: u64, attempt: u32, worker: Option<&str>, text: String) {
        self.events.push((task.clone(), LogEvent { at_ms, attempt, worker: worker.map(str::to_string), text }));
    }
}

/// The scheduler.
#[derive(Debug, Clone)]
pub struct Scheduler {
    state: State,
    workers: BTreeMap<String, WorkerRec>,
    leases: BTreeMap<String, BTreeSet<TaskId>>,
    /// Last reported progress and status line of leased tasks; ephemeral, like the workers.
    progress: BTreeMap<TaskId, (f64, String)>,
    /// Where the lease scan of a stage (pipeline, revision, stage) starts: every task of a
    /// lower shard is terminal, so none of them can be leased. Without it a lease walks past
    /// all of a stage's finished tasks. Ephemeral (a missing entry is shard 0); retry-failed,
    /// the one way a terminal task becomes runnable again, drops its pipeline's entries.
    scan_from: HashMap<(String, u32, String), u32>,
    config: Config,
}

fn splitmix(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Scheduler {
    /// An empty scheduler.
    pub fn new(config: Config) -> Self {
        Scheduler {
            state: State { rng: 0x5eed, ..State::default() },
            workers: BTreeMap::new(),
            leases: BTreeMap::new(),
            progress: BTreeMap::new(),
            scan_from: HashMap::new(),
            config,
        }
    }

    /// Restarts from a persisted state at `now_ms`: no worker is known yet, and every live
    /// lease gets a fresh deadline so that a worker that reconnects can keep it.
    pub fn restore(config: Config, mut state: State, now_ms: u64) -> Self {
        let mut leases: BTreeMap<String, BTreeSet<TaskId>> = BTreeMap::new();
        let timeouts: BTreeMap<TaskId, u64> =
            state.tasks.keys().map(|id| (id.clone(), timeout_of(&state, id))).collect();
        for t in state.tasks.values_mut() {
            if let TaskState::Leased { worker, deadline_ms, since_ms } = &mut t.state {
                *deadline_ms = now_ms + timeouts.get(&t.id).copied().unwrap_or(10_000);
                if *since_ms == 0 {
                    // A lease from a store written before leases recorded their start.
                    *since_ms = now_ms;
                }
                leases.entry(worker.clone()).or_default().insert(t.id.clone());
            }
        }
        Scheduler {
            state,
            workers: BTreeMap::new(),
            leases,
            progress: BTreeMap::new(),
            scan_from: HashMap::new(),
            config,
        }
    }

    /// The persisted state.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Live workers.
    pub fn workers(&self) -> &BTreeMap<String, WorkerRec> {
        &self.workers
    }

    /// Last reported progress of a leased task.
    pub fn progress(&self, task: &TaskId) -> Option<f64> {
        self.live(task).map(|(p, _)| p)
    }

    /// Last reported progress and status line of a leased task.
    pub fn live(&self, task: &TaskId) -> Option<(f64, &str)> {
        match self.state.tasks.get(task).map(|t| &t.state) {
            Some(TaskState::Leased { .. }) => self.progress.get(task).map(|(p, m)| (*p, m.as_str())),
            _ => None,
        }
    }

    /// Tasks a worker holds.
    pub fn leases_of(&self, worker: &str) -> usize {
        self.leases.get(worker).map(BTreeSet::len).unwrap_or(0)
    }

    /// Handles one event at time `now_ms`.
    pub fn handle(&mut self, now_ms: u64, event: Event) -> (Reply, Changes) {
        let mut ch = Changes::default();
        let reply = match event {
            Event::Submit(spec) => self.submit(spec, now_ms, &mut ch),
            Event::WorkerJoined { worker, capabilities, slots } => {
                let (info, problem) =
                    self.workers.get(&worker).map(|w| (w.info.clone(), w.problem.clone())).unwrap_or_default();
                self.workers.insert(
                    worker,
                    WorkerRec { capabilities: capabilities.into_iter().collect(), slots, info, problem },
                );
                Reply::Done(0)
            }
            Event::WorkerInfo(info) => match self.workers.get_mut(&info.worker) {
                // Only a worker whose token is alive: a late answer must not revive a lost one.
                Some(w) => {
                    w.capabilities = info.capabilities.iter().copied().collect();
                    w.slots = info.slots;
                    w.info = Some(info);
                    w.problem = None;
                    Reply::Done(0)
                }
                None => Reply::Refused(format!("worker {} is not alive", info.worker)),
            },
            Event::WorkerUnreadable { worker, problem } => match self.workers.get_mut(&worker) {
                Some(w) => {
                    w.problem = Some(problem);
                    Reply::Done(0)
                }
                None => Reply::Refused(format!("worker {worker} is not alive")),
            },
            Event::WorkerLost { worker } => {
                self.workers.remove(&worker);
                let held: Vec<TaskId> = self.leases.remove(&worker).unwrap_or_default().into_iter().collect();
                for id in &held {
                    self.fail_attempt(id, FailureKind::Transport, format!("worker {worker} was lost"), now_ms, &mut ch);
                    ch.requeued += 1;
                }
                Reply::Done(held.len())
            }
            Event::LeaseRequest(req) => Reply::Lease(self.lease(req, now_ms, &mut ch)),
            Event::Heartbeat(hb) => Reply::Ack(self.heartbeat(hb, now_ms, &mut ch)),
            Event::Report(r) => Reply::Ack(self.report(r, now_ms, &mut ch)),
            Event::Tick => {
                // Only leased tasks can expire, and every one is in some worker's lease set.
                let expired: Vec<(TaskId, String)> = self
                    .leases
                    .values()
                    .flatten()
                    .filter_map(|id| match self.state.tasks.get(id).map(|t| &t.state) {
                        Some(TaskState::Leased { worker, deadline_ms, .. }) if *deadline_ms <= now_ms => {
                            Some((id.clone(), worker.clone()))
                        }
                        _ => None,
                    })
                    .collect();
                for (id, worker) in &expired {
                    if let Some(l) = self.leases.get_mut(worker) {
                        l.remove(id);
                    }
                    let ms = timeout_of(&self.state, id);
                    self.fail_attempt(
                        id,
                        FailureKind::Transport,
                        format!("lease expired: no heartbeat from {worker} for {ms} ms"),
                        now_ms,
                        &mut ch,
                    );
                    ch.requeued += 1;
                }
                Reply::Done(expired.len())
            }
            Event::Cancel(p) => self.cancel(&p, now_ms, &mut ch),
            Event::RetryFailed(p) => self.retry_failed(&p, now_ms, &mut ch),
        };
        (reply, ch)
    }

    fn submit(&mut self, spec: PipelineSpec, now_ms: u64, ch: &mut Changes) -> Reply {
        let name = spec.name.clone();
        let order = match spec.topological_order() {
            Ok(o) => o,
            Err(e) => return Reply::Refused(e),
        };
        let executors: Vec<String> =
            spec.stages.iter().map(|s| protocol::spec::executor_version(&self.config.code_version, &s.kind)).collect();
        // The same spec with an executor whose outputs changed (a kind's version bumped,
        // another code version) is a new revision: that kind's tasks rerun, the rest come
        // from the cache.
        let revision = match self.state.pipelines.get(&name) {
            Some(p) if p.spec == spec && self.executors_of(p) == executors => {
                return Reply::Submitted { pipeline: name, revision: p.revision, unchanged: true, cached: 0 };
            }
            Some(p) => p.revision + 1,
            None => 1,
        };
        if let Err(e) = self.check_from_cache(&spec, &order) {
            return Reply::Refused(e);
        }
        // A new revision replaces the old one: its unfinished tasks stop.
        self.cancel_tasks(|id| id.pipeline == name, now_ms, ch);
        let pass = self.state.pipelines.values().map(|p| p.pass).fold(f64::INFINITY, f64::min);
        let pass = if pass.is_finite() { pass } else { 0.0 };
        for stage in &spec.stages {
            for shard in 0..stage.shards {
                let id = TaskId { pipeline: name.clone(), revision, stage: stage.name.clone(), shard };
                ch.tasks.insert(id.clone());
                self.state.tasks.insert(
                    id.clone(),
                    TaskRec {
                        id,
                        state: TaskState::Blocked,
                        attempt: 0,
                        retries_used: 0,
                        last_error: None,
                        key: None,
                        inputs: Vec::new(),
                        checkpoint: None,
                        started_ms: None,
                        finished_ms: None,
                    },
                );
            }
        }
        self.state.pipelines.insert(name.clone(), PipelineRec { spec, revision, pass, order, executors });
        ch.pipelines.insert(name.clone());
        let before: usize = self.count_cached(&name);
        self.advance(&name, now_ms, ch);
        let cached = self.count_cached(&name) - before;
        Reply::Submitted { pipeline: name, revision, unchanged: false, cached }
    }

    /// Refuses a spec whose `from_cache` stages would run any task: the tasks the cache
    /// would serve are worked out stage by stage in `order` as [`Self::advance`] serves them
    /// (a stage is served when each of its inputs was, with their outputs in shard order).
    fn check_from_cache(&self, spec: &PipelineSpec, order: &[String]) -> Result<(), String> {
        if !spec.stages.iter().any(|s| s.from_cache) {
            return Ok(());
        }
        let mut served: BTreeMap<&str, Option<Vec<ArtifactId>>> = BTreeMap::new();
        let mut missing = Vec::new();
        for name in order {
            let Some(stage) = spec.stage(name) else { continue };
            let inputs: Option<Vec<ArtifactId>> = stage
                .inputs
                .iter()
                .map(|i| served.get(i.as_str()).cloned().flatten())
                .collect::<Option<Vec<_>>>()
                .map(|v| v.concat());
            let outputs = inputs.as_ref().and_then(|inputs| {
                let mut all = Vec::new();
                for shard in 0..stage.shards {
                    all.extend(self.state.cache.get(&self.task_key(stage, shard, inputs))?.iter().cloned());
                }
                Some(all)
            });
            if stage.from_cache && outputs.is_none() {
                missing.push(format!("`{name}`"));
            }
            served.insert(name.as_str(), outputs);
        }
        if missing.is_empty() {
            return Ok(());
        }
        const SHOWN: usize = 6;
        if missing.len() > SHOWN {
            let more = missing.len() - SHOWN;
            missing.truncate(SHOWN);
            missing.push(format!("and {more} more"));
        }
        Err(format!(
            "pipeline `{}`: stage{} {} {} marked `from_cache`, but {} work is not in this store's cache (or has not \
             finished, or was made by another version of the executors), so {} would run again: submit it to the \
             cluster (or `g2a run --out` folder) whose store holds the work this file reuses, or remove `from_cache` \
             to compute it here",
            spec.name,
            if missing.len() == 1 { "" } else { "s" },
            missing.join(", "),
            if missing.len() == 1 { "is" } else { "are" },
            if missing.len() == 1 { "its" } else { "their" },
            if missing.len() == 1 { "it" } else { "they" },
        ))
    }

    /// The cache key of `stage`'s task `shard` on `inputs` (the input stages' outputs, in
    /// stage then shard order), with this coordinator's executor version of its kind.
    fn task_key(&self, stage: &protocol::StageSpec, shard: u32, inputs: &[ArtifactId]) -> TaskKey {
        let executor = protocol::spec::executor_version(&self.config.code_version, &stage.kind);
        TaskKey::new(&stage.effect_json(), shard, stage.shards, inputs, &executor)
    }

    /// The executors a revision was submitted with (see [`PipelineRec::executors`]).
    fn executors_of(&self, p: &PipelineRec) -> Vec<String> {
        if !p.executors.is_empty() {
            return p.executors.clone();
        }
        p.spec.stages.iter().map(|s| format!("{}/{}", self.config.code_version, s.kind)).collect()
    }

    fn count_cached(&self, pipeline: &str) -> usize {
        let Some(rev) = self.state.pipelines.get(pipeline).map(|p| p.revision) else { return 0 };
        self.state
            .tasks
            .values()
            .filter(|t| {
                t.id.pipeline == pipeline
                    && t.id.revision == rev
                    && matches!(t.state, TaskState::Completed { cached: true, .. })
            })
            .count()
    }

    /// Tasks of revision `revision` of `pipeline`, stage `stage`, in shard order: a range of
    /// the task map (ids sort by pipeline, revision, stage, shard), not a scan.
    fn stage_iter<'a>(&'a self, pipeline: &str, revision: u32, stage: &str) -> impl Iterator<Item = &'a TaskRec> + 'a {
        self.stage_range(pipeline, revision, stage, 0)
    }

    /// Tasks of a stage from shard `from` on, in shard order.
    fn stage_range<'a>(
        &'a self,
        pipeline: &str,
        revision: u32,
        stage: &str,
        from: u32,
    ) -> impl Iterator<Item = &'a TaskRec> + 'a {
        let id = |shard| TaskId { pipeline: pipeline.to_string(), revision, stage: stage.to_string(), shard };
        self.state.tasks.range(id(from)..=id(u32::MAX)).map(|(_, t)| t)
    }

    /// Tasks of revision `revision` of `pipeline`, stage `stage`.
    fn stage_tasks(&self, pipeline: &str, revision: u32, stage: &str) -> Vec<&TaskRec> {
        self.stage_iter(pipeline, revision, stage).collect()
    }

    /// Unblocks stages whose inputs completed, fails those whose inputs failed, serves
    /// cached tasks; repeats until nothing changes.
    fn advance(&mut self, pipeline: &str, now_ms: u64, ch: &mut Changes) {
        let Some(p) = self.state.pipelines.get(pipeline).cloned() else { return };
        loop {
            let mut changed = false;
            for stage_name in &p.order {
                let Some(stage) = p.spec.stage(stage_name) else { continue };
                let blocked: Vec<TaskId> = self
                    .stage_iter(pipeline, p.revision, stage_name)
                    .filter(|t| t.state == TaskState::Blocked)
                    .map(|t| t.id.clone())
                    .collect();
                if blocked.is_empty() {
                    continue;
                }
                let mut inputs = Vec::new();
                let mut verdict: Option<TaskState> = None;
                let mut complete = true;
                for input in &stage.inputs {
                    for t in self.stage_iter(pipeline, p.revision, input) {
                        match &t.state {
                            TaskState::Completed { outputs, .. } => inputs.extend(outputs.iter().cloned()),
                            TaskState::Failed { .. } => {
                                verdict = Some(TaskState::Failed { error: format!("input stage `{input}` failed") });
                            }
                            TaskState::Cancelled => verdict = verdict.or(Some(TaskState::Cancelled)),
                            _ => complete = false,
                        }
                    }
                }
                for id in blocked {
                    let key = self.task_key(stage, id.shard, &inputs);
                    let cached = self.state.cache.get(&key).cloned();
                    let Some(t) = self.state.tasks.get_mut(&id) else { continue };
                    if let Some(v) = &verdict {
                        if let TaskState::Failed { error } = v {
                            t.last_error = Some(error.clone());
                            ch.log(&id, now_ms, t.attempt, None, format!("not run: {error}"));
                        }
                        t.enter(v.clone(), now_ms);
                    } else if complete {
                        t.inputs = inputs.clone();
                        t.key = Some(key);
                        let state = match cached {
                            Some(outputs) => TaskState::Completed { outputs, cached: true },
                            None => TaskState::Ready { not_before_ms: 0 },
                        };
                        t.enter(state, now_ms);
                        if t.state.is_terminal() {
                            ch.log(
                                &id,
                                now_ms,
                                t.attempt,
                                None,
                                "served from the cache (same key completed before)".into(),
                            );
                        }
                    } else {
                        continue;
                    }
                    ch.tasks.insert(id);
                    changed = true;
                }
            }
            if !changed {
                return;
            }
        }
    }

    fn lease(&mut self, req: protocol::msg::LeaseRequest, now_ms: u64, ch: &mut Changes) -> LeaseReply {
        let worker = self.workers.entry(req.worker.clone()).or_insert_with(|| WorkerRec {
            capabilities: BTreeSet::new(),
            slots: 0,
            info: None,
            problem: None,
        });
        worker.capabilities = req.capabilities.iter().copied().collect();
        worker.slots = req.slots.max(worker.slots);
        let caps = worker.capabilities.clone();
        if req.slots == 0 {
            return LeaseReply::NoWork;
        }
        // The runnable task of each pipeline, in stage order then shard order; each stage's
        // scan starts past its leading terminal tasks, and moves that start on.
        let mut best: Option<(f64, String, TaskId)> = None;
        let mut moved: Vec<((String, u32, String), u32)> = Vec::new();
        for (name, p) in &self.state.pipelines {
            let candidate = p.order.iter().find_map(|stage_name| {
                let stage = p.spec.stage(stage_name)?;
                if !stage.requires.iter().all(|c| caps.contains(c)) {
                    return None;
                }
                let at = (name.clone(), p.revision, stage_name.clone());
                let from = self.scan_from.get(&at).copied().unwrap_or(0);
                let (mut next, mut leading) = (from, true);
                let found = self.stage_range(name, p.revision, stage_name, from).find(|t| {
                    if leading && t.state.is_terminal() {
                        next = t.id.shard.saturating_add(1);
                    } else {
                        leading = false;
                    }
                    matches!(t.state, TaskState::Ready { not_before_ms } if not_before_ms <= now_ms)
                });
                debug_assert_eq!(
                    found.map(|t| &t.id),
                    self.stage_iter(name, p.revision, stage_name)
                        .find(|t| matches!(t.state, TaskState::Ready { not_before_ms } if not_before_ms <= now_ms))
                        .map(|t| &t.id),
                    "the scan's start skips only terminal tasks"
                );
                if next != from {
                    moved.push((at, next));
                }
                found.map(|t| t.id.clone())
            });
            if let Some(id) = candidate
                && best.as_ref().is_none_or(|b| p.pass < b.0)
            {
                best = Some((p.pass, name.clone(), id));
            }
        }
        self.scan_from.extend(moved);
        let Some((_, pname, id)) = best else { return LeaseReply::NoWork };
        let Some(p) = self.state.pipelines.get_mut(&pname) else { return LeaseReply::NoWork };
        p.pass += 1.0 / f64::from(p.spec.priority.max(1));
        let Some(stage) = p.spec.stage(&id.stage).cloned() else { return LeaseReply::NoWork };
        ch.pipelines.insert(pname);
        let input_groups = self.input_groups(&id, &stage);
        let Some(t) = self.state.tasks.get_mut(&id) else { return LeaseReply::NoWork };
        t.attempt += 1;
        self.progress.insert(id.clone(), (0.0, String::new()));
        let leased = TaskState::Leased {
            worker: req.worker.clone(),
            deadline_ms: now_ms + stage.heartbeat_timeout_ms,
            since_ms: now_ms,
        };
        t.enter(leased, now_ms);
        ch.tasks.insert(id.clone());
        let resume = t.checkpoint.as_ref().map(|c| format!(", resuming from checkpoint {c}")).unwrap_or_default();
        ch.log(&id, now_ms, t.attempt, Some(&req.worker), format!("leased by {}{resume}", req.worker));
        self.leases.entry(req.worker).or_default().insert(id.clone());
        LeaseReply::Granted(Box::new(Lease {
            task: id,
            attempt: t.attempt,
            shards: stage.shards,
            heartbeat_ms: (stage.heartbeat_timeout_ms / 3).max(50),
            inputs: t.inputs.clone(),
            checkpoint: t.checkpoint.clone(),
            input_groups,
            stage,
        }))
    }

    /// The outputs of the input stages' tasks, in the order `advance` concatenated them.
    fn input_groups(&self, id: &TaskId, stage: &protocol::StageSpec) -> Vec<protocol::msg::InputGroup> {
        let Some(p) = self.state.pipelines.get(&id.pipeline) else { return Vec::new() };
        let mut out = Vec::new();
        for input in &stage.inputs {
            let kind = p.spec.stage(input).map(|s| s.kind.clone()).unwrap_or_default();
            for t in self.stage_iter(&id.pipeline, id.revision, input) {
                if let TaskState::Completed { outputs, .. } = &t.state {
                    out.push(protocol::msg::InputGroup {
                        stage: input.clone(),
                        kind: kind.clone(),
                        shard: t.id.shard,
                        outputs: outputs.clone(),
                    });
                }
            }
        }
        out
    }

    /// Checks that `worker` holds the current attempt of `task`.
    fn holds(&self, worker: &str, task: &TaskId, attempt: u32) -> Result<(), String> {
        let Some(t) = self.state.tasks.get(task) else { return Err(format!("unknown task {task}")) };
        match &t.state {
            TaskState::Leased { worker: w, .. } if w == worker && t.attempt == attempt => Ok(()),
            TaskState::Leased { .. } if t.attempt != attempt => {
                Err(format!("stale attempt {attempt} of {task}: the current attempt is {}", t.attempt))
            }
            TaskState::Leased { worker: w, .. } => Err(format!("{task} is leased to {w}, not {worker}")),
            s => Err(format!("{task} is {} (attempt {}), not leased by attempt {attempt}", s.name(), t.attempt)),
        }
    }

    fn heartbeat(&mut self, hb: Heartbeat, now_ms: u64, ch: &mut Changes) -> Ack {
        if let Err(e) = self.holds(&hb.worker, &hb.task, hb.attempt) {
            ch.stale += 1;
            return Ack::Refused(e);
        }
        let timeout = timeout_of(&self.state, &hb.task);
        if let Some(t) = self.state.tasks.get_mut(&hb.task)
            && let TaskState::Leased { deadline_ms, .. } = &mut t.state
        {
            // Deadlines are not persisted on renewal: a restart gives every lease a fresh one.
            *deadline_ms = now_ms + timeout;
            let progress = if hb.progress.is_finite() { hb.progress.clamp(0.0, 1.0) } else { 0.0 };
            self.progress.insert(hb.task.clone(), (progress, hb.message));
            if let Some(c) = hb.checkpoint
                && t.checkpoint.as_ref() != Some(&c)
            {
                ch.log(&hb.task, now_ms, hb.attempt, Some(&hb.worker), format!("checkpoint {c}"));
                t.checkpoint = Some(c);
                ch.tasks.insert(hb.task.clone());
            }
        }
        Ack::Ok
    }

    fn report(&mut self, r: Report, now_ms: u64, ch: &mut Changes) -> Ack {
        if let Err(e) = self.holds(&r.worker, &r.task, r.attempt) {
            ch.stale += 1;
            return Ack::Refused(e);
        }
        if let Some(l) = self.leases.get_mut(&r.worker) {
            l.remove(&r.task);
        }
        let kind = self
            .state
            .pipelines
            .get(&r.task.pipeline)
            .and_then(|p| p.spec.stage(&r.task.stage))
            .map(|s| s.kind.clone())
            .unwrap_or_default();
        if let Some(TaskState::Leased { since_ms, .. }) = self.state.tasks.get(&r.task).map(|t| &t.state) {
            let outcome = if matches!(r.outcome, Outcome::Completed(_)) { "completed" } else { "failed" };
            ch.finished.push((kind.clone(), outcome, now_ms.saturating_sub(*since_ms) as f64 / 1000.0));
        }
        for line in r.log {
            ch.log(&r.task, now_ms, r.attempt, Some(&r.worker), line);
        }
        match r.outcome {
            Outcome::Completed(outputs) => {
                if let Some(t) = self.state.tasks.get_mut(&r.task) {
                    if let Some(key) = &t.key {
                        self.state.cache.insert(key.clone(), outputs.clone());
                        ch.cache.insert(key.clone());
                    }
                    self.progress.remove(&r.task);
                    for id in &outputs {
                        ch.lineage.push(Lineage {
                            id: id.clone(),
                            task: r.task.clone(),
                            kind: kind.clone(),
                            attempt: r.attempt,
                            inputs: t.inputs.clone(),
                            at_ms: now_ms,
                        });
                    }
                    ch.log(
                        &r.task,
                        now_ms,
                        r.attempt,
                        Some(&r.worker),
                        format!("completed: {} artifacts", outputs.len()),
                    );
                    t.enter(TaskState::Completed { outputs, cached: false }, now_ms);
                    ch.tasks.insert(r.task.clone());
                }
                // Only a stage that takes this one as input can be unblocked by it (tasks of
                // stages without inputs are unblocked by the submission itself).
                let feeds = self.state.pipelines.get(&r.task.pipeline).is_some_and(|p| {
                    p.revision == r.task.revision && p.spec.stages.iter().any(|s| s.inputs.contains(&r.task.stage))
                });
                if feeds {
                    self.advance(&r.task.pipeline, now_ms, ch);
                }
            }
            Outcome::Failed { kind, error } => self.fail_attempt(&r.task, kind, error, now_ms, ch),
        }
        Ack::Ok
    }

    /// An attempt ended badly: retry with backoff, or fail the task and its dependents (at
    /// once when the failure is of a kind no retry mends).
    fn fail_attempt(&mut self, id: &TaskId, kind: FailureKind, error: String, now_ms: u64, ch: &mut Changes) {
        let retries = self
            .state
            .pipelines
            .get(&id.pipeline)
            .and_then(|p| p.spec.stage(&id.stage))
            .map(|s| s.retries)
            .unwrap_or(0);
        let (base, cap) = (self.config.backoff_base_ms, self.config.backoff_cap_ms);
        let jitter = splitmix(&mut self.state.rng);
        let Some(t) = self.state.tasks.get_mut(id) else { return };
        let TaskState::Leased { worker, .. } = &t.state else { return };
        let worker = worker.clone();
        self.progress.remove(id);
        t.last_error = Some(error.clone());
        ch.tasks.insert(id.clone());
        if kind.retryable() && t.retries_used < retries {
            t.retries_used += 1;
            // Full jitter: uniform in [0, min(cap, base * 2^(attempt - 1))].
            let bound = base.saturating_mul(1u64 << (t.attempt.saturating_sub(1)).min(20)).min(cap);
            let delay = jitter % (bound + 1);
            t.enter(TaskState::Ready { not_before_ms: now_ms + delay }, now_ms);
            ch.retried += 1;
            let left = retries - t.retries_used;
            ch.log(
                id,
                now_ms,
                t.attempt,
                Some(&worker),
                format!("attempt failed ({}): {error}; retry in {delay} ms ({left} retries left)", kind.as_str()),
            );
        } else {
            let why = if kind.retryable() {
                format!("failed for good after {} attempts ({}): {error}", t.attempt, kind.as_str())
            } else {
                format!("failed for good, not retried ({}: another attempt would fail alike): {error}", kind.as_str())
            };
            ch.log(id, now_ms, t.attempt, Some(&worker), why);
            t.enter(TaskState::Failed { error }, now_ms);
            let p = id.pipeline.clone();
            self.advance(&p, now_ms, ch);
        }
    }

    fn cancel_tasks(&mut self, which: impl Fn(&TaskId) -> bool, now_ms: u64, ch: &mut Changes) -> usize {
        let mut n = 0;
        for t in self.state.tasks.values_mut().filter(|t| which(&t.id) && !t.state.is_terminal()) {
            if let TaskState::Leased { worker, .. } = &t.state
                && let Some(l) = self.leases.get_mut(worker)
            {
                l.remove(&t.id);
            }
            self.progress.remove(&t.id);
            t.enter(TaskState::Cancelled, now_ms);
            ch.tasks.insert(t.id.clone());
            ch.log(&t.id, now_ms, t.attempt, None, "cancelled".into());
            n += 1;
        }
        n
    }

    fn cancel(&mut self, pipeline: &str, now_ms: u64, ch: &mut Changes) -> Reply {
        if !self.state.pipelines.contains_key(pipeline) {
            return Reply::Refused(format!("no pipeline named `{pipeline}`"));
        }
        Reply::Done(self.cancel_tasks(|id| id.pipeline == pipeline, now_ms, ch))
    }

    fn retry_failed(&mut self, pipeline: &str, now_ms: u64, ch: &mut Changes) -> Reply {
        let Some(rev) = self.state.pipelines.get(pipeline).map(|p| p.revision) else {
            return Reply::Refused(format!("no pipeline named `{pipeline}`"));
        };
        let mut n = 0;
        self.scan_from.retain(|(p, _, _), _| p != pipeline);
        for t in self.state.tasks.values_mut().filter(|t| t.id.pipeline == pipeline && t.id.revision == rev) {
            if matches!(t.state, TaskState::Failed { .. }) {
                t.retries_used = 0;
                t.enter(TaskState::Blocked, now_ms);
                ch.tasks.insert(t.id.clone());
                ch.log(&t.id, now_ms, t.attempt, None, "requeued by retry-failed".into());
                n += 1;
            }
        }
        self.advance(pipeline, now_ms, ch);
        Reply::Done(n)
    }

    /// Why runnable tasks of `pipeline` wait: capability sets no live worker has.
    pub fn waiting_reasons(&self, pipeline: &str) -> Vec<String> {
        let Some(p) = self.state.pipelines.get(pipeline) else { return Vec::new() };
        let mut out = BTreeSet::new();
        for stage in &p.spec.stages {
            let ready = self
                .stage_tasks(pipeline, p.revision, &stage.name)
                .iter()
                .any(|t| matches!(t.state, TaskState::Ready { .. }));
            let served = self.workers.values().any(|w| stage.requires.iter().all(|c| w.capabilities.contains(c)));
            if ready && !served {
                out.insert(format!(
                    "stage `{}` needs a worker with {:?}; no live worker has them",
                    stage.name, stage.requires
                ));
            }
        }
        out.into_iter().collect()
    }
}

fn timeout_of(state: &State, id: &TaskId) -> u64 {
    state
        .pipelines
        .get(&id.pipeline)
        .and_then(|p| p.spec.stage(&id.stage))
        .map(|s| s.heartbeat_timeout_ms)
        .unwrap_or(10_000)
}
