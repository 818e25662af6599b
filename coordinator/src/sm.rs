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

use protocol::msg::{FailureKind, Lineage};
use protocol::{ArtifactId, PipelineSpec, TaskId, TaskKey};

mod attempts;
mod records;

pub use records::*;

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
    /// lease gets a fresh deadline so that a worker that reconnects can keep it. Times come
    /// from another run's clock, so none is trusted to lie in the future: a retry's backoff
    /// ends within the longest backoff from now (a wall clock stepped back between the runs
    /// would otherwise hold the task for as long as the step).
    pub fn restore(config: Config, mut state: State, now_ms: u64) -> Self {
        let mut leases: BTreeMap<String, BTreeSet<TaskId>> = BTreeMap::new();
        let timeouts: BTreeMap<TaskId, u64> =
            state.tasks.keys().map(|id| (id.clone(), timeout_of(&state, id))).collect();
        let latest_retry = now_ms.saturating_add(config.backoff_cap_ms);
        for t in state.tasks.values_mut() {
            if let TaskState::Ready { not_before_ms } = &mut t.state {
                *not_before_ms = (*not_before_ms).min(latest_retry);
            }
            if let TaskState::Leased { worker, deadline_ms, since_ms, .. } = &mut t.state {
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
                    let lost = format!("worker {worker} was lost");
                    self.fail_attempt(id, (FailureKind::Transport, lost, true), now_ms, &mut ch);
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
                    let expired = format!("lease expired: no heartbeat from {worker} for {ms} ms");
                    self.fail_attempt(id, (FailureKind::Transport, expired, false), now_ms, &mut ch);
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
                        reported: None,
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
