//! The coordinator's Zenoh side: the request/reply endpoints (leases, heartbeats, reports,
//! client calls, chunked artifact transfers), each answered by applying its event to the
//! state machine, and the liveliness watch that learns which workers are alive and asks
//! each what it is.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use protocol::TaskId;
use protocol::msg::{
    self, Ack, BlobChunk, BlobGet, BlobPut, BlobPutReply, Control, ControlReply, StatusView, WorkerInfo, WorkerView,
    keys,
};
use zenoh::Wait;

use super::{ServiceError, Shared, WORKER_INFO_ASKS, artifact_views, poisoned, spawn, zerr};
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
                Ok(r) => reply_of(s, Event::LeaseRequest(r), |r| match r {
                    Reply::Lease(l) => msg::encode(&l),
                    _ => msg::encode(&msg::LeaseReply::NoWork),
                }),
                Err(e) => {
                    // A worker of another build asks again every poll: said at the 1st,
                    // 2nd, 4th, 8th ... refusal, so the log says it without filling up.
                    static REFUSED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
                    let n = REFUSED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    if n.is_power_of_two() {
                        tracing::warn!("bad lease request ({n} so far): {e}");
                    }
                    msg::encode(&msg::LeaseReply::NoWork)
                }
            }),
        ),
        (keys::heartbeat(c), Arc::new(|s, p| ack_call(s, msg::decode::<msg::Heartbeat>(p).map(Event::Heartbeat)))),
        (keys::report(c), Arc::new(|s, p| s.report_call(p))),
        (keys::control(c), Arc::new(|s, p| msg::encode(&s.control(p)))),
        (keys::blob_put(c), Arc::new(|s, p| msg::encode(&s.blob_put(p)))),
        (keys::blob_get(c), Arc::new(|s, p| s.blob_get(p))),
    ];
    for (key, handler) in handlers {
        let q = Arc::new(session.declare_queryable(&key).wait().map_err(zerr)?);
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
                    if let Err(e) = shared.apply(event) {
                        tracing::error!("store commit failed: {e}");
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
            let alive = shared.core.lock().is_ok_and(|c| c.sched.workers().contains_key(&worker));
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
    pub(super) fn status(&self, only: Option<&str>) -> Option<StatusView> {
        Some(self.core.lock().ok()?.status(only))
    }

    pub(super) fn workers(&self) -> Option<Vec<WorkerView>> {
        let core = self.core.lock().ok()?;
        let sched = &core.sched;
        Some(
            sched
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
                .collect(),
        )
    }

    pub(super) fn logs(&self, task: &TaskId) -> ControlReply {
        self.core.lock().map_or_else(|_| poisoned(), |core| core.logs(task))
    }

    pub(super) fn artifacts(&self) -> ControlReply {
        // Outside the scheduler lock: the folder walk must not hold up leases and heartbeats,
        // and lineage reads need only a handle on the database (sled is safe to share).
        artifact_views(&self.blobs, &self.flusher)
            .map_or_else(|e| ControlReply::Refused(e.to_string()), ControlReply::Artifacts)
    }

    pub(super) fn control(&self, payload: &[u8]) -> ControlReply {
        let call = match msg::decode::<Control>(payload) {
            Ok(c) => c,
            Err(e) => return ControlReply::Refused(e.to_string()),
        };
        // The refusal of a mutating call with a wrong token, `None` when the token is right.
        let refused = |t: &str| {
            if t == self.token {
                None
            } else {
                // Logged without the value.
                tracing::warn!("refused a mutating call with a wrong cluster token");
                self.metrics.auth_refused.inc();
                Some(ControlReply::Refused(
                    "wrong cluster token; pass the cluster's token with --token or G2A_TOKEN".into(),
                ))
            }
        };
        let (token, event) = match call {
            Control::Status { pipeline } => {
                return self.status(pipeline.as_deref()).map_or_else(poisoned, ControlReply::Status);
            }
            Control::Workers => return self.workers().map_or_else(poisoned, ControlReply::Workers),
            Control::Artifacts => return self.artifacts(),
            Control::Logs { task } => return self.logs(&task),
            Control::Lineage { id } => {
                return self.core.lock().map_or_else(|_| poisoned(), |core| core.lineage(&id));
            }
            Control::ArtifactGc { token: t } => {
                if let Some(r) = refused(&t) {
                    return r;
                }
                // References are read under the lock, blobs removed outside it (heartbeats must not
                // queue behind a folder walk). A blob that becomes referenced meanwhile is either
                // already referenced (cache hits, inputs) or was just uploaded, which refreshes its
                // time, and gc keeps everything younger than 10 minutes.
                let keep = match self.core.lock() {
                    Ok(c) => crate::blobs::referenced(c.sched.state()),
                    Err(_) => return poisoned(),
                };
                return match self.blobs.gc(&keep, Duration::from_secs(600)) {
                    Ok(r) => ControlReply::Ok(format!(
                        "removed {} artifacts ({} bytes), kept {} (blobs younger than 10 minutes are always kept)",
                        r.removed, r.bytes_freed, r.kept
                    )),
                    Err(e) => ControlReply::Refused(e.to_string()),
                };
            }
            Control::Submit { token, spec } => (token, Event::Submit(spec)),
            Control::Cancel { token, pipeline } => (token, Event::Cancel(pipeline)),
            Control::RetryFailed { token, pipeline } => (token, Event::RetryFailed(pipeline)),
        };
        if let Some(r) = refused(&token) {
            return r;
        }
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

    /// A report call: stores its inline outputs, judges the report, and answers the next
    /// lease request it carries, all in one commit.
    pub(super) fn report_call(&self, payload: &[u8]) -> Vec<u8> {
        let (call, bytes) = match msg::decode_with_bytes::<msg::ReportCall>(payload) {
            Ok(x) => x,
            Err(e) => return msg::encode(&msg::ReportReply { ack: Ack::Refused(e.to_string()), next: None }),
        };
        let mut report = call.report;
        if let Err(e) = self.store_inline(&call.inline, bytes)
            && matches!(report.outcome, msg::Outcome::Completed(_))
        {
            report.outcome = msg::Outcome::failed(msg::FailureKind::Storage, e);
        }
        let mut events = vec![self.checked_report(report)];
        let asked = call.next.is_some();
        events.extend(call.next.map(Event::LeaseRequest));
        match self.apply_all(events) {
            Ok(replies) => {
                let mut replies = replies.into_iter();
                let ack = match replies.next() {
                    Some(Reply::Ack(a)) => a,
                    other => Ack::Refused(format!("unexpected reply {other:?}")),
                };
                let next = asked.then(|| match replies.next() {
                    Some(Reply::Lease(l)) => l,
                    _ => msg::LeaseReply::NoWork,
                });
                msg::encode(&msg::ReportReply { ack, next })
            }
            // Not durable, so not acknowledged: the worker asks again.
            Err(e) => {
                tracing::error!("store commit failed: {e}");
                Vec::new()
            }
        }
    }

    /// Stores the outputs whose bytes came with a report, each checked against its id.
    pub(super) fn store_inline(&self, inline: &[msg::InlineOutput], bytes: &[u8]) -> Result<(), String> {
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

    /// A completion whose outputs are not all stored is a failed attempt: registering it
    /// would point the cache and every downstream task at missing bytes.
    pub(super) fn checked_report(&self, mut r: msg::Report) -> Event {
        if let msg::Outcome::Completed(outputs) = &r.outcome
            && let Some(missing) = outputs.iter().find(|id| !self.blobs.contains(id))
        {
            r.outcome = msg::Outcome::failed(
                msg::FailureKind::Transport,
                format!("output {missing} is not in the artifact store; outputs must be uploaded before the report"),
            );
        }
        Event::Report(r)
    }

    pub(super) fn blob_put(&self, payload: &[u8]) -> BlobPutReply {
        let (put, bytes) = match msg::decode_with_bytes::<BlobPut>(payload) {
            Ok(x) => x,
            Err(e) => return BlobPutReply::Refused(e.to_string()),
        };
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

fn reply_of(shared: &Shared, event: Event, f: impl Fn(Reply) -> Vec<u8>) -> Vec<u8> {
    match shared.apply(event) {
        Ok(r) => f(r),
        // The change is not durable, so it must not be acknowledged.
        Err(e) => {
            tracing::error!("store commit failed: {e}");
            Vec::new()
        }
    }
}

fn ack_call(shared: &Shared, event: Result<Event, msg::WireError>) -> Vec<u8> {
    match event {
        Ok(e) => reply_of(shared, e, |r| match r {
            Reply::Ack(a) => msg::encode(&a),
            other => msg::encode(&Ack::Refused(format!("unexpected reply {other:?}"))),
        }),
        Err(e) => msg::encode(&Ack::Refused(e.to_string())),
    }
}
