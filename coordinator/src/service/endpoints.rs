//! The coordinator's Zenoh side: the request/reply endpoints (leases, heartbeats, reports,
//! client calls, chunked artifact transfers), each answered by applying its event to the
//! state machine, and the liveliness watch that learns which workers are alive and asks
//! each what it is.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use protocol::TaskId;
use protocol::msg::{
    self, Ack, BlobChunk, BlobGet, BlobPut, BlobPutReply, Control, ControlCall, ControlReply, StatusView, UploadGrant,
    WorkerInfo, WorkerView, keys,
};
use zenoh::Wait;

use super::{ServiceError, Shared, WORKER_INFO_ASKS, artifact_views, refused, spawn, zerr};
use crate::blobs::ChunkProgress;
use crate::sm::{Event, Reply};

/// Serving threads per queryable: enough for calls from many workers to share a flush.
const THREADS_PER_ENDPOINT: usize = 4;

/// Declares the request/reply endpoints of cluster `c`, each served by its threads until `stop`.
pub(super) fn serve(
    session: &zenoh::Session,
    shared: &Arc<Shared>,
    c: &str,
    stop: &Arc<AtomicBool>,
    threads: &mut Vec<JoinHandle<()>>,
) -> Result<(), ServiceError> {
    type Handler = Arc<dyn Fn(&Shared, &[u8]) -> Vec<u8> + Send + Sync>;
    let handlers: Vec<(String, Handler)> = vec![
        (
            keys::lease(c),
            Arc::new(|s, p| match msg::decode::<msg::LeaseRequest>(p) {
                Ok(r) => {
                    if let Err(refused) = s.admit(&r) {
                        return msg::encode(&refused);
                    }
                    let worker = r.worker.clone();
                    reply_of(s, Event::LeaseRequest(r), |r| match r {
                        Reply::Lease(l) => msg::encode(&s.sealed(&worker, l)),
                        _ => msg::encode(&msg::LeaseReply::NoWork),
                    })
                }
                Err(e) => {
                    // A worker of another build asks again every poll.
                    static REFUSED: AtomicU64 = AtomicU64::new(0);
                    if let Some(n) = now_and_then(&REFUSED) {
                        tracing::warn!("bad lease request ({n} so far): {e}");
                    }
                    msg::encode(&msg::LeaseReply::NoWork)
                }
            }),
        ),
        (keys::heartbeat(c), Arc::new(|s, p| s.heartbeat_call(p))),
        (keys::report(c), Arc::new(|s, p| s.report_call(p))),
        (keys::control(c), Arc::new(|s, p| msg::encode(&s.control(p)))),
        (keys::blob_put(c), Arc::new(|s, p| msg::encode(&s.blob_put(p)))),
        (keys::blob_get(c), Arc::new(|s, p| s.blob_get(p))),
    ];
    for (key, handler) in handlers {
        // Complete: it answers every query on its key, so a caller needs no other answer.
        let q = Arc::new(session.declare_queryable(&key).complete(true).wait().map_err(zerr)?);
        let short = key.trim_start_matches(&format!("g2a/{c}/coord/")).replace('/', "-");
        for i in 0..THREADS_PER_ENDPOINT {
            let (q, shared, stop, handler) = (q.clone(), shared.clone(), stop.clone(), handler.clone());
            threads.push(spawn(
                format!("g2a-coord-{short}-{i}"),
                Box::new(move || {
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        let Ok(query) = q.recv() else { return };
                        let payload = query.payload().map(|z| z.to_bytes().into_owned()).unwrap_or_default();
                        let out = handler(&shared, &payload);
                        let _ = query.reply(query.key_expr().clone(), out).wait();
                    }
                }),
            )?);
        }
    }
    Ok(())
}

/// Follows the workers' liveliness tokens: a token appears when a worker joins and vanishes
/// when it dies; a joined worker is then asked what it is, off the liveliness thread.
pub(super) fn watch_workers(
    session: &zenoh::Session,
    shared: &Arc<Shared>,
    c: &str,
    threads: &mut Vec<JoinHandle<()>>,
) -> Result<(), ServiceError> {
    let sub = session.liveliness().declare_subscriber(keys::workers(c)).history(true).wait().map_err(zerr)?;
    let prefix = format!("g2a/{c}/workers/");
    let (ask_tx, ask_rx) = std::sync::mpsc::sync_channel::<String>(1024);
    {
        let shared = shared.clone();
        threads.push(spawn(
            "g2a-coord-liveliness".into(),
            Box::new(move || {
                while let Ok(sample) = sub.recv() {
                    let worker = sample.key_expr().as_str().trim_start_matches(&prefix).to_string();
                    let event = match sample.kind() {
                        zenoh::sample::SampleKind::Put => {
                            let _ = ask_tx.try_send(worker.clone());
                            Event::WorkerJoined { worker, capabilities: Vec::new(), slots: 0 }
                        }
                        zenoh::sample::SampleKind::Delete => Event::WorkerLost { worker },
                    };
                    match shared.apply(event) {
                        Ok(_) | Err(ServiceError::Halted(_)) => {}
                        Err(e) => tracing::error!("store commit failed: {e}"),
                    }
                }
            }),
        )?);
    }
    let (shared, session, cluster) = (shared.clone(), session.clone(), c.to_string());
    threads.push(spawn(
        "g2a-coord-worker-info".into(),
        Box::new(move || ask_workers(&shared, &session, &cluster, &ask_rx)),
    )?);
    Ok(())
}

/// Asks each worker `ask` names what it is; a worker that gave no answer is asked again,
/// later each time, while its token is alive.
fn ask_workers(shared: &Shared, session: &zenoh::Session, cluster: &str, ask: &std::sync::mpsc::Receiver<String>) {
    // A worker that gave no answer is asked again, later each time, while its
    // token is alive: just after it joins (or on a loaded host) its info
    // queryable may not be reachable within the timeout, and without its info
    // it has no metrics address (no Prometheus target) in `g2a workers`.
    let mut again: Vec<(String, u32, Instant)> = Vec::new();
    loop {
        let due = again.iter().enumerate().min_by_key(|(_, r)| r.2).map(|(i, r)| (i, r.2));
        let (worker, attempt) = match due {
            None => match ask.recv() {
                Ok(worker) => (worker, 0),
                Err(_) => break,
            },
            Some((i, at)) => match ask.recv_timeout(at.saturating_duration_since(Instant::now())) {
                Ok(worker) => (worker, 0),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                    let (worker, attempt, _) = again.swap_remove(i);
                    (worker, attempt)
                }
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            },
        };
        if attempt == 0 {
            again.retain(|r| r.0 != worker);
        } else {
            let alive = shared.core().is_ok_and(|c| c.sched.workers().contains_key(&worker));
            if !alive {
                continue;
            }
        }
        let answer = session
            .get(keys::worker_info(cluster, &worker))
            .timeout(Duration::from_secs(3))
            .wait()
            .ok()
            .and_then(|r| r.recv().ok())
            .and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().into_owned()));
        match answer.map(|p| msg::decode::<WorkerInfo>(&p)) {
            Some(Ok(info)) => {
                let _ = shared.apply(Event::WorkerInfo(info));
            }
            Some(Err(e)) => {
                let problem = format!("its announcement cannot be read: {e}");
                tracing::warn!(worker = %worker, "gets no work: {problem}");
                let _ = shared.apply(Event::WorkerUnreadable { worker, problem });
            }
            None if attempt + 1 < WORKER_INFO_ASKS => {
                let wait = Duration::from_millis(250 << attempt);
                again.push((worker, attempt + 1, Instant::now() + wait));
            }
            None => tracing::warn!(
                worker = %worker,
                "did not say what it is ({WORKER_INFO_ASKS} asks); it is known from its lease requests only"
            ),
        }
    }
}

impl Shared {
    pub(super) fn status(&self, only: Option<&str>, counts_only: bool) -> Result<StatusView, ServiceError> {
        Ok(self.core()?.status(only, counts_only))
    }

    pub(super) fn workers(&self) -> Result<Vec<WorkerView>, ServiceError> {
        let core = self.core()?;
        let sched = &core.sched;
        Ok(sched
            .workers()
            .iter()
            .map(|(id, w)| WorkerView {
                info: w.info.clone().unwrap_or_else(|| WorkerInfo {
                    worker: id.clone(),
                    capabilities: w.capabilities.iter().copied().collect(),
                    slots: w.slots,
                    gpus: 0,
                    metrics_addr: None,
                    version: String::new(),
                    kinds: Vec::new(),
                }),
                leases: sched.leases_of(id),
                problem: w.problem.clone(),
            })
            .collect())
    }

    pub(super) fn logs(&self, task: &TaskId) -> ControlReply {
        self.core().map_or_else(|e| refused(&e), |core| core.logs(task))
    }

    pub(super) fn artifacts(&self) -> ControlReply {
        // Outside the scheduler lock: the folder walk must not hold up leases and heartbeats,
        // and lineage reads need only a handle on the database (sled is safe to share).
        artifact_views(&self.blobs, &*self.flusher)
            .map_or_else(|e| ControlReply::Refused(e.to_string()), ControlReply::Artifacts)
    }

    pub(super) fn control(&self, payload: &[u8]) -> ControlReply {
        let ControlCall { token, call } = match msg::decode::<ControlCall>(payload) {
            Ok(c) => c,
            Err(e) => return ControlReply::Refused(e.to_string()),
        };
        if (call.mutates() || !self.open_reads) && !token.matches(&self.token) {
            // Logged without the value.
            tracing::warn!(mutating = call.mutates(), "refused a client call without the right cluster token");
            self.metrics.refused("control");
            let what = if call.mutates() { "a call that changes the cluster" } else { "this coordinator's reads" };
            let why = if token.is_empty() { "no cluster token" } else { "a wrong cluster token" };
            return ControlReply::Refused(format!(
                "{why} for {what}; pass the cluster's token with --token or G2A_TOKEN"
            ));
        }
        self.answer(call)
    }

    /// Answers a client call whose caller has shown what it needs.
    pub(super) fn answer(&self, call: Control) -> ControlReply {
        let event = match call {
            Control::Status { pipeline, counts_only } => {
                return self
                    .status(pipeline.as_deref(), counts_only)
                    .map_or_else(|e| refused(&e), ControlReply::Status);
            }
            Control::Workers => return self.workers().map_or_else(|e| refused(&e), ControlReply::Workers),
            Control::Artifacts => return self.artifacts(),
            Control::Logs { task } => return self.logs(&task),
            Control::Lineage { id } => {
                return self.core().map_or_else(|e| refused(&e), |core| core.lineage(&id));
            }
            Control::ArtifactGc => {
                // What to remove is found without any lock (heartbeats must not queue behind a
                // folder walk). Then, with reports and checkpoints held off by the gc guard, the
                // references are read again and only what is still unreferenced goes: an output
                // accepted in between stays. The minimum age (10 minutes by default) spares
                // what was uploaded for a report not yet sent.
                let min_age = self.limits.gc_min_age_secs;
                let referenced = || self.core().map(|c| crate::blobs::referenced(c.sched.state()));
                let keep = match referenced() {
                    Ok(keep) => keep,
                    Err(e) => return refused(&e),
                };
                let plan = match self.blobs.collectable(&keep, Duration::from_secs(min_age)) {
                    Ok(plan) => plan,
                    Err(e) => return ControlReply::Refused(e.to_string()),
                };
                std::thread::sleep(self.gc_pause);
                let _no_new_references = self.gc_guard.write().unwrap_or_else(std::sync::PoisonError::into_inner);
                let keep = match referenced() {
                    Ok(keep) => keep,
                    Err(e) => return refused(&e),
                };
                std::thread::sleep(self.gc_pause);
                return match self.blobs.remove_unless(plan, &keep) {
                    Ok(r) => ControlReply::Ok(format!(
                        "removed {} artifacts ({} bytes), kept {} (blobs younger than {min_age} s are always kept)",
                        r.removed, r.bytes_freed, r.kept
                    )),
                    Err(e) => ControlReply::Refused(e.to_string()),
                };
            }
            Control::Submit { spec } => {
                let mut problems: Vec<String> = spec.validate().err().into_iter().collect();
                if problems.is_empty() {
                    problems = (self.check.0)(&spec);
                }
                if !problems.is_empty() {
                    return ControlReply::Refused(format!(
                        "the pipeline was not submitted:\n  {}",
                        problems.join("\n  ")
                    ));
                }
                Event::Submit(spec)
            }
            Control::Cancel { pipeline } => Event::Cancel(pipeline),
            Control::RetryFailed { pipeline } => Event::RetryFailed(pipeline),
        };
        match self.apply(event) {
            Ok(Reply::Submitted { pipeline, revision, unchanged, cached }) => ControlReply::Ok(if unchanged {
                format!("pipeline {pipeline} revision {revision} unchanged")
            } else {
                format!("pipeline {pipeline} revision {revision} submitted ({cached} tasks from the cache)")
            }),
            Ok(Reply::Done(n)) => ControlReply::Ok(format!("{n} tasks changed")),
            Ok(Reply::Refused(m)) => ControlReply::Refused(m),
            Ok(other) => ControlReply::Refused(format!("unexpected reply {other:?}")),
            Err(e) => ControlReply::Refused(format!("not durable, not applied: {e}")),
        }
    }

    /// A report call: checks each report's lease secret, stores its inline outputs, judges
    /// the reports, and answers the next lease request the call carries, all in one commit.
    pub(super) fn report_call(&self, payload: &[u8]) -> Vec<u8> {
        let (call, bytes) = match msg::decode_with_bytes::<msg::ReportCall>(payload) {
            Ok(x) => x,
            Err(e) => return msg::encode(&msg::ReportReply { acks: vec![Ack::Refused(e.to_string())], next: None }),
        };
        let n = call.reports.len();
        if n > msg::MAX_LEASES_PER_REQUEST as usize {
            self.metrics.limit_hit("reports_per_call", 1);
            let why = format!(
                "the call carried {n} reports, over the {} one call may carry: send them in several calls",
                msg::MAX_LEASES_PER_REQUEST
            );
            return msg::encode(&msg::ReportReply { acks: vec![Ack::Refused(why); n], next: None });
        }
        // Judged before anything is stored: a call with a report that lacks its lease's
        // secret stores no byte, judges no report and asks for nothing (a worker's own
        // reports always carry their secrets, so it is a forgery).
        for item in &call.reports {
            let r = &item.report;
            if let Err(e) = self.holds_secret("report", &r.worker, &r.task, r.attempt, &r.secret) {
                return msg::encode(&msg::ReportReply { acks: vec![Ack::Refused(e); n], next: None });
            }
        }
        // A next request without the token: the reports still count, and the worker learns
        // why it gets no next task.
        let (next, refused) = match call.next.map(|n| self.admit(&n).map(|()| n)) {
            Some(Ok(n)) => (Some(n), None),
            Some(Err(refused)) => (None, Some(refused)),
            None => (None, None),
        };
        // From the outputs' check until the completions are in the state: see `gc_guard`.
        let _pinned = self.gc_guard.read().unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut events = Vec::with_capacity(n + 1);
        let mut rest = bytes;
        for item in call.reports {
            // Its outputs' bytes come first in what is left (all of it if they claim more).
            let len =
                item.inline.iter().try_fold(0usize, |a, o| usize::try_from(o.len).ok().and_then(|l| a.checked_add(l)));
            let (mine, after) = rest.split_at(len.unwrap_or(usize::MAX).min(rest.len()));
            rest = after;
            let mut report = item.report;
            report.log = self.capped_log(std::mem::take(&mut report.log));
            events.push(self.report_event(report, &item.inline, mine));
        }
        let asked = next.as_ref().map(|r| r.worker.clone());
        events.extend(next.map(Event::LeaseRequest));
        match self.apply_all(events) {
            Ok(replies) => {
                let mut replies = replies.into_iter();
                let acks = (0..n)
                    .map(|_| match replies.next() {
                        Some(Reply::Ack(a)) => a,
                        other => Ack::Refused(format!("unexpected reply {other:?}")),
                    })
                    .collect();
                let next = match asked {
                    Some(worker) => Some(match replies.next() {
                        Some(Reply::Lease(l)) => self.sealed(&worker, l),
                        _ => msg::LeaseReply::NoWork,
                    }),
                    None => refused,
                };
                msg::encode(&msg::ReportReply { acks, next })
            }
            // Not durable, so not acknowledged: the worker asks again.
            Err(e) => {
                not_durable(&e);
                Vec::new()
            }
        }
    }

    /// Stores the outputs whose bytes came with a report, each checked against its id.
    pub(super) fn store_inline(&self, inline: &[msg::InlineOutput], bytes: &[u8]) -> Result<(), String> {
        if bytes.len() as u64 > msg::INLINE_REPORT_BYTES {
            return Err(format!(
                "the report carried {} bytes of inline outputs, over the {} a report may carry; upload larger outputs",
                bytes.len(),
                msg::INLINE_REPORT_BYTES
            ));
        }
        let mut at = 0usize;
        for o in inline {
            let end = usize::try_from(o.len).ok().and_then(|n| at.checked_add(n)).filter(|e| *e <= bytes.len());
            let Some(end) = end else {
                return Err(format!(
                    "inline output {} of {} bytes runs past the {} bytes the report carried",
                    o.id,
                    o.len,
                    bytes.len()
                ));
            };
            self.blobs.put_small(&bytes[at..end], &o.id).map_err(|e| format!("storing inline output {}: {e}", o.id))?;
            self.metrics.artifact_bytes_in.inc_by(o.len);
            at = end;
        }
        Ok(())
    }

    pub(super) fn blob_put(&self, payload: &[u8]) -> BlobPutReply {
        let (put, bytes) = match msg::decode_with_bytes::<BlobPut>(payload) {
            Ok(x) => x,
            Err(e) => return BlobPutReply::Refused(e.to_string()),
        };
        let granted = match &put.grant {
            UploadGrant::Lease { worker, task, attempt, secret } => {
                self.holds_secret("upload", worker, task, *attempt, secret)
            }
            UploadGrant::Token(t) if t.matches(&self.token) => Ok(()),
            UploadGrant::Token(_) => {
                self.metrics.refused("upload");
                Err("an upload needs a lease's secret or the cluster token; pass the token with --token or G2A_TOKEN"
                    .to_string())
            }
        };
        if let Err(e) = granted {
            return BlobPutReply::Refused(e);
        }
        let limits = &self.limits;
        if put.total > limits.max_artifact_bytes {
            self.metrics.limit_hit("artifact_bytes", 1);
            return BlobPutReply::Refused(format!(
                "an artifact of {} bytes is over this coordinator's {} (--max-artifact-mib)",
                put.total, limits.max_artifact_bytes
            ));
        }
        if put.offset == 0
            && self.blobs.files().partial_bytes().saturating_add(put.total) > limits.max_pending_upload_bytes
        {
            self.metrics.limit_hit("pending_upload_bytes", 1);
            return BlobPutReply::Refused(format!(
                "partial uploads hold too much to start one of {} bytes (at most {} in all, --max-pending-upload-mib); try again later",
                put.total, limits.max_pending_upload_bytes
            ));
        }
        self.metrics.artifact_bytes_in.inc_by(bytes.len() as u64);
        match self.blobs.put_chunk(&put.upload, &put.id, put.offset, put.total, bytes) {
            Ok(ChunkProgress::Need(n)) => BlobPutReply::Need(n),
            Ok(ChunkProgress::Stored) => BlobPutReply::Stored,
            Err(e) => BlobPutReply::Refused(e.to_string()),
        }
    }

    pub(super) fn blob_get(&self, payload: &[u8]) -> Vec<u8> {
        let get = match msg::decode::<BlobGet>(payload) {
            Ok(g) => g,
            Err(e) => return msg::encode_with_bytes(&BlobChunk::Error(e.to_string()), &[]),
        };
        if !self.open_reads && !get.token.matches(&self.token) {
            self.metrics.refused("download");
            let refusal =
                "this coordinator serves artifacts only with the cluster token; pass it with --token or G2A_TOKEN";
            return msg::encode_with_bytes(&BlobChunk::Error(refusal.into()), &[]);
        }
        match self.blobs.read_chunk(&get.id, get.offset, get.len.min(msg::CHUNK_BYTES)) {
            Ok((total, bytes)) => {
                self.metrics.artifact_bytes_out.inc_by(bytes.len() as u64);
                msg::encode_with_bytes(&BlobChunk::Data { offset: get.offset.min(total), total }, &bytes)
            }
            Err(e) => msg::encode_with_bytes(&BlobChunk::Error(e.to_string()), &[]),
        }
    }

    /// Prometheus HTTP service discovery: one target group per worker that serves metrics.
    pub(super) fn service_discovery(&self) -> serde_json::Value {
        let groups: Vec<serde_json::Value> = self
            .workers()
            .unwrap_or_default()
            .into_iter()
            .filter_map(|w| {
                let addr = w.info.metrics_addr?;
                Some(serde_json::json!({
                    "targets": [addr],
                    "labels": {"worker": w.info.worker, "cluster": self.cluster},
                }))
            })
            .collect();
        serde_json::Value::Array(groups)
    }
}

/// Counts one more of something that repeats every poll; its count when it is the 1st, 2nd,
/// 4th, 8th ... time, so a log says it without filling up.
fn now_and_then(counter: &AtomicU64) -> Option<u64> {
    let n = counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
    n.is_power_of_two().then_some(n)
}

fn reply_of(shared: &Shared, event: Event, f: impl Fn(Reply) -> Vec<u8>) -> Vec<u8> {
    match shared.apply(event) {
        Ok(r) => f(r),
        // The change is not durable, so it must not be acknowledged.
        Err(e) => {
            not_durable(&e);
            Vec::new()
        }
    }
}

/// Logs a call left unanswered because its change is not durable (once for a stopped
/// coordinator: it said why when it stopped).
fn not_durable(e: &ServiceError) {
    if !matches!(e, ServiceError::Halted(_)) {
        tracing::error!("store commit failed: {e}");
    }
}

impl Shared {
    /// Lets a lease request in when it carries the cluster token; the refusal otherwise.
    pub(super) fn admit(&self, r: &msg::LeaseRequest) -> Result<(), msg::LeaseReply> {
        if r.token.matches(&self.token) {
            return Ok(());
        }
        self.metrics.refused("lease");
        // Such a worker asks again every poll.
        static REFUSED: AtomicU64 = AtomicU64::new(0);
        if let Some(n) = now_and_then(&REFUSED) {
            tracing::warn!(worker = %r.worker, "refused a lease request without the right cluster token ({n} so far)");
        }
        Err(msg::LeaseReply::Refused(
            "this worker's cluster token is wrong or missing: start it with the cluster's token (--token or G2A_TOKEN)"
                .into(),
        ))
    }

    /// A granted lease with its secret, which only the worker it is granted to learns.
    pub(super) fn sealed(&self, worker: &str, reply: msg::LeaseReply) -> msg::LeaseReply {
        match reply {
            msg::LeaseReply::Granted(mut leases) => {
                for l in &mut leases {
                    l.secret = self.lease_key.secret(worker, &l.task, l.attempt);
                }
                msg::LeaseReply::Granted(leases)
            }
            other => other,
        }
    }

    /// Checks that a `call` for (worker, task, attempt) carries that lease's secret; a call
    /// without it is refused and counted.
    pub(super) fn holds_secret(
        &self,
        call: &str,
        worker: &str,
        task: &TaskId,
        attempt: u32,
        secret: &protocol::LeaseSecret,
    ) -> Result<(), String> {
        if self.lease_key.verify(worker, task, attempt, secret) {
            return Ok(());
        }
        self.metrics.refused(call);
        tracing::warn!(worker = %worker, task = %task, attempt, "refused a {call} without its lease's secret");
        Err(format!("the {call} does not carry the secret of {worker}'s lease on attempt {attempt} of {task}"))
    }

    /// An attempt's log as the store keeps it: its last `max_log_lines` lines, each cut to
    /// `max_log_line_chars`.
    fn capped_log(&self, mut log: Vec<String>) -> Vec<String> {
        let limits = &self.limits;
        if log.len() > limits.max_log_lines {
            self.metrics.limit_hit("log_lines", 1);
            log.drain(..log.len() - limits.max_log_lines);
        }
        for line in &mut log {
            if let Some(cut) = super::cut_line(line, limits.max_log_line_chars) {
                self.metrics.limit_hit("log_line_chars", 1);
                *line = cut;
            }
        }
        log
    }

    /// Removes partial uploads idle past their expiry.
    pub(super) fn sweep_partial_uploads(&self) {
        let expiry = Duration::from_secs(self.limits.partial_upload_expiry_secs);
        match self.blobs.files().sweep_partials(expiry) {
            Ok((0, _)) => {}
            Ok((n, bytes)) => {
                self.metrics.limit_hit("partial_upload_expiry", n as u64);
                tracing::info!("removed {n} partial uploads ({bytes} bytes) idle for over {expiry:?}");
            }
            Err(e) => tracing::warn!("sweeping partial uploads: {e}"),
        }
    }

    /// A heartbeat: its lease's secret checked, and its checkpoint, when it names one, uploaded.
    pub(super) fn heartbeat_call(&self, payload: &[u8]) -> Vec<u8> {
        let mut hb = match msg::decode::<msg::Heartbeat>(payload) {
            Ok(hb) => hb,
            Err(e) => return msg::encode(&Ack::Refused(e.to_string())),
        };
        if let Err(e) = self.holds_secret("heartbeat", &hb.worker, &hb.task, hb.attempt, &hb.secret) {
            return msg::encode(&Ack::Refused(e));
        }
        if let Some(cut) = super::cut_line(&hb.message, self.limits.max_log_line_chars) {
            self.metrics.limit_hit("log_line_chars", 1);
            hb.message = cut;
        }
        // From the checkpoint's check until it is in the state: see `gc_guard`.
        let _pinned =
            hb.checkpoint.is_some().then(|| self.gc_guard.read().unwrap_or_else(std::sync::PoisonError::into_inner));
        if let Some(c) = hb.checkpoint.as_ref().filter(|c| !self.blobs.contains(c)) {
            return msg::encode(&Ack::Refused(format!(
                "checkpoint {c} is not in the artifact store; a checkpoint is uploaded before the heartbeat that names it"
            )));
        }
        reply_of(self, Event::Heartbeat(hb), |r| match r {
            Reply::Ack(a) => msg::encode(&a),
            other => msg::encode(&Ack::Refused(format!("unexpected reply {other:?}"))),
        })
    }

    /// A report's event once its inline outputs are stored. A completion whose inline
    /// outputs could not be stored, or whose outputs are not all in the store, is a failed
    /// attempt: registering it would point the cache and every downstream task at missing bytes.
    fn report_event(&self, mut report: msg::Report, inline: &[msg::InlineOutput], bytes: &[u8]) -> Event {
        if let Err(e) = self.store_inline(inline, bytes)
            && matches!(report.outcome, msg::Outcome::Completed(_))
        {
            report.outcome = msg::Outcome::failed(msg::FailureKind::Storage, e);
        }
        if let msg::Outcome::Completed(outputs) = &report.outcome
            && let Some(missing) = outputs.iter().find(|id| !self.blobs.contains(id))
        {
            report.outcome = msg::Outcome::failed(
                msg::FailureKind::Transport,
                format!("output {missing} is not in the artifact store; outputs must be uploaded before the report"),
            );
        }
        Event::Report(report)
    }
}
