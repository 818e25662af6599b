//! An attempt's life in the scheduler: the lease that starts it, its heartbeats, and the
//! report that ends it, retried by its failure's kind.

use protocol::TaskId;
use protocol::msg::{Ack, FailureKind, Heartbeat, Lease, LeaseReply, Outcome, Report};

use super::*;

impl Scheduler {
    pub(super) fn lease(&mut self, req: protocol::msg::LeaseRequest, now_ms: u64, ch: &mut Changes) -> LeaseReply {
        let worker = self.workers.entry(req.worker.clone()).or_insert_with(|| WorkerRec {
            capabilities: BTreeSet::new(),
            slots: 0,
            info: None,
            problem: None,
        });
        worker.capabilities = req.capabilities.iter().copied().collect();
        // Until the worker says what it is, its requests say at least how many leases it takes.
        if worker.info.is_none() {
            worker.slots = req.slots.max(worker.slots);
        }
        let caps = worker.capabilities.clone();
        if req.slots == 0 {
            return LeaseReply::NoWork;
        }
        // Asked again after a lost reply: the leases it was granted, not new ones.
        let again = self.granted_to(&req);
        if !again.is_empty() {
            ch.regranted += again.len();
            let leases: Vec<Lease> = again.iter().filter_map(|id| self.regrant(id, now_ms)).collect();
            return if leases.is_empty() { LeaseReply::NoWork } else { LeaseReply::Granted(leases) };
        }
        let held = self.leases_of(&req.worker);
        let room = if req.capacity > 0 { (req.capacity as usize).saturating_sub(held) } else { usize::MAX };
        if room == 0 {
            ch.at_capacity += 1;
            return LeaseReply::NoWork;
        }
        let want = (req.slots.min(protocol::msg::MAX_LEASES_PER_REQUEST) as usize).min(room);
        let mut leases = Vec::with_capacity(want);
        while leases.len() < want {
            match self.lease_one(&req, &caps, now_ms, ch) {
                Some(l) => leases.push(l),
                None => break,
            }
        }
        if leases.is_empty() { LeaseReply::NoWork } else { LeaseReply::Granted(leases) }
    }

    /// Leases the next runnable task that `caps` can run to `req`'s worker, if any.
    fn lease_one(
        &mut self,
        req: &protocol::msg::LeaseRequest,
        caps: &BTreeSet<protocol::Capability>,
        now_ms: u64,
        ch: &mut Changes,
    ) -> Option<Lease> {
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
        let (_, pname, id) = best?;
        let p = self.state.pipelines.get_mut(&pname)?;
        p.pass += 1.0 / f64::from(p.spec.priority.max(1));
        let stage = p.spec.stage(&id.stage).cloned()?;
        ch.pipelines.insert(pname);
        let t = self.state.tasks.get_mut(&id)?;
        t.attempt += 1;
        self.progress.insert(id.clone(), (0.0, String::new()));
        let leased = TaskState::Leased {
            worker: req.worker.clone(),
            deadline_ms: now_ms + stage.heartbeat_timeout_ms,
            since_ms: now_ms,
            request: req.request,
        };
        t.enter(leased, now_ms);
        ch.tasks.insert(id.clone());
        let resume = t.checkpoint.as_ref().map(|c| format!(", resuming from checkpoint {c}")).unwrap_or_default();
        ch.log(&id, now_ms, t.attempt, Some(&req.worker), format!("leased by {}{resume}", req.worker));
        self.leases.entry(req.worker.clone()).or_default().insert(id.clone());
        self.granted(&id, stage)
    }

    /// The tasks a worker holds by the lease request `req` (asked again), if any.
    fn granted_to(&self, req: &protocol::msg::LeaseRequest) -> Vec<TaskId> {
        if req.request == 0 {
            return Vec::new();
        }
        let Some(held) = self.leases.get(&req.worker) else { return Vec::new() };
        held.iter()
            .filter(|id| {
                matches!(self.state.tasks.get(*id).map(|t| &t.state),
                    Some(TaskState::Leased { request, .. }) if *request == req.request)
            })
            .cloned()
            .collect()
    }

    /// The lease on `id` granted before, its deadline renewed as a heartbeat renews it (not
    /// persisted: a restart gives every lease a fresh one).
    fn regrant(&mut self, id: &TaskId, now_ms: u64) -> Option<Lease> {
        let timeout = timeout_of(&self.state, id);
        let stage = self.state.pipelines.get(&id.pipeline).and_then(|p| p.spec.stage(&id.stage)).cloned()?;
        if let Some(t) = self.state.tasks.get_mut(id)
            && let TaskState::Leased { deadline_ms, .. } = &mut t.state
        {
            *deadline_ms = now_ms + timeout;
        }
        self.granted(id, stage)
    }

    /// The lease of the current attempt of the leased task `id`, of stage `stage`.
    fn granted(&self, id: &TaskId, stage: protocol::StageSpec) -> Option<Lease> {
        let t = self.state.tasks.get(id)?;
        Some(Lease {
            task: id.clone(),
            attempt: t.attempt,
            // The service seals it: the state machine holds no secret.
            secret: protocol::LeaseSecret::default(),
            shards: stage.shards,
            heartbeat_ms: (stage.heartbeat_timeout_ms / 3).max(50),
            inputs: t.inputs.clone(),
            checkpoint: t.checkpoint.clone(),
            input_groups: self.input_groups(id, &stage),
            stage,
        })
    }

    /// The outputs of the input stages' tasks, in the order `advance` concatenated them.
    pub(super) fn input_groups(&self, id: &TaskId, stage: &protocol::StageSpec) -> Vec<protocol::msg::InputGroup> {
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
    pub(super) fn holds(&self, worker: &str, task: &TaskId, attempt: u32) -> Result<(), String> {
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

    pub(super) fn heartbeat(&mut self, hb: Heartbeat, now_ms: u64, ch: &mut Changes) -> Ack {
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

    pub(super) fn report(&mut self, r: Report, now_ms: u64, ch: &mut Changes) -> Ack {
        if let Err(e) = self.holds(&r.worker, &r.task, r.attempt) {
            // Sent again after a lost reply: acknowledged as the first was, applied once.
            if self.state.tasks.get(&r.task).is_some_and(|t| t.reported == Some(r.attempt) && t.attempt == r.attempt) {
                ch.duplicate_reports += 1;
                return Ack::Ok;
            }
            ch.stale += 1;
            return Ack::Refused(e);
        }
        if let Some(t) = self.state.tasks.get_mut(&r.task) {
            t.reported = Some(r.attempt);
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
            Outcome::Failed { kind, error } => self.fail_attempt(&r.task, (kind, error, false), now_ms, ch),
        }
        Ack::Ok
    }

    /// An attempt ended badly: retry with backoff, or fail the task and its dependents (at
    /// once when the failure is of a kind no retry mends). With `lost` (the attempt was
    /// lost with its worker) the task's first retry is runnable at once, as a pod of a lost
    /// node is placed again at once (the loss says nothing against the task); a task whose
    /// workers keep being lost backs off from its second retry on, as after any failure.
    pub(super) fn fail_attempt(
        &mut self,
        id: &TaskId,
        failure: (FailureKind, String, bool),
        now_ms: u64,
        ch: &mut Changes,
    ) {
        let (kind, error, lost) = failure;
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
            let delay = if lost && t.retries_used == 1 { 0 } else { jitter % (bound + 1) };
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
}
