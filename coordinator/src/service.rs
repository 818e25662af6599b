//! The coordinator's Zenoh service: one session (router mode by default, so a small cluster
//! needs no separate `zenohd`), queryables for leases, heartbeats, reports, client calls and
//! chunked artifact transfers, a liveliness subscriber that learns which workers are alive
//! (and asks each what it is), and the HTTP side (`/metrics`, Prometheus service discovery
//! of the workers, the status as JSON).
//!
//! Every call runs the state machine and writes its changes to the store under one lock,
//! then flushes outside it before the reply is sent: calls served at the same moment by
//! different threads share one disk sync (group commit), and none is acknowledged before
//! its own change is durable. The service uses Zenoh's blocking API on named threads; only
//! the HTTP side runs an async executor, and it never touches the disk.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use protocol::TaskId;
use protocol::msg::{
    self, Ack, ArtifactView, BlobChunk, BlobGet, BlobPut, BlobPutReply, Control, ControlReply, PipelineView,
    StatusView, TaskLog, TaskView, WorkerInfo, WorkerView, keys,
};
use zenoh::Wait;

use crate::blobs::{Artifacts, BlobStore, ChunkProgress};
use crate::metrics::Metrics;
use crate::sm::{Config, Event, Reply, Scheduler, TaskState};
use crate::store::{SledStore, Store};

/// How to run the coordinator.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// Cluster name: the key-expression prefix.
    pub cluster: String,
    /// Zenoh endpoints to listen on (for example `tcp/127.0.0.1:7447`).
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to (a router elsewhere), usually none.
    pub connect: Vec<String>,
    /// Folder of the sled database and the blobs.
    pub store: PathBuf,
    /// The cluster token that mutating calls must carry.
    pub token: String,
    /// A Zenoh configuration file (TLS, authentication, access control) to start from.
    pub zenoh_config: Option<PathBuf>,
    /// How often leases are checked for expiry.
    pub tick_ms: u64,
    /// Where the HTTP side listens (`/metrics`, `/sd`, `/api/status`); `None` for nowhere.
    pub http: Option<String>,
    /// Flush outside the scheduler lock so concurrent calls share disk syncs (the default);
    /// `false` flushes each call under the lock, one at a time (for comparison).
    pub group_commit: bool,
    /// Scheduler settings.
    pub scheduler: Config,
}

/// Errors of the service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// Zenoh refused a configuration or failed to start.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The blob store failed.
    #[error(transparent)]
    Blobs(#[from] crate::blobs::BlobError),
    /// The HTTP side failed to start.
    #[error(transparent)]
    Http(#[from] telemetry::HttpError),
}

fn zerr(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(e.to_string())
}

/// Milliseconds since the Unix epoch: persisted deadlines must survive a restart.
pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// Builds a Zenoh configuration: the file's settings, then the endpoints, multicast
/// scouting off.
pub fn zenoh_config(
    file: Option<&PathBuf>,
    mode: &str,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, ServiceError> {
    let mut c = match file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| ServiceError::Zenoh(format!("{}: {e}", p.display())))?,
        None => zenoh::Config::default(),
    };
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    c.insert_json5("mode", &format!("\"{mode}\"")).map_err(zerr)?;
    c.insert_json5("listen/endpoints", &json(listen)).map_err(zerr)?;
    c.insert_json5("connect/endpoints", &json(connect)).map_err(zerr)?;
    c.insert_json5("scouting/multicast/enabled", "false").map_err(zerr)?;
    Ok(c)
}

struct Core {
    sched: Scheduler,
    store: SledStore,
}

impl Core {
    /// The pipelines (or the one named) with their current revision's tasks.
    fn status(&self, only: Option<&str>) -> StatusView {
        let sched = &self.sched;
        let st = sched.state();
        let pipelines = st
            .pipelines
            .iter()
            .filter(|(n, _)| only.is_none_or(|o| o == n.as_str()))
            .map(|(name, p)| {
                let tasks: Vec<TaskView> = st
                    .tasks
                    .values()
                    .filter(|t| t.id.pipeline == *name && t.id.revision == p.revision)
                    .map(|t| TaskView {
                        name: t.id.to_string(),
                        task: t.id.clone(),
                        state: t.state.name().to_string(),
                        attempt: t.attempt,
                        worker: match &t.state {
                            TaskState::Leased { worker, .. } => Some(worker.clone()),
                            _ => None,
                        },
                        error: match &t.state {
                            TaskState::Failed { error } => Some(error.clone()),
                            _ => t.last_error.clone(),
                        },
                        cached: matches!(t.state, TaskState::Completed { cached: true, .. }),
                        outputs: match &t.state {
                            TaskState::Completed { outputs, .. } => outputs.clone(),
                            _ => Vec::new(),
                        },
                        progress: sched.progress(&t.id),
                        started_ms: t.started_ms,
                        finished_ms: t.finished_ms,
                    })
                    .collect();
                let mut counts = std::collections::BTreeMap::new();
                for t in &tasks {
                    *counts.entry(t.state.clone()).or_insert(0) += 1;
                }
                PipelineView {
                    name: name.clone(),
                    revision: p.revision,
                    counts,
                    waiting: sched.waiting_reasons(name),
                    tasks,
                }
            })
            .collect();
        StatusView { pipelines, workers: sched.workers().keys().cloned().collect() }
    }

    /// A task's attempts and log lines.
    fn logs(&self, task: &TaskId) -> ControlReply {
        let Some(t) = self.sched.state().tasks.get(task) else {
            return ControlReply::Refused(format!("no task {task}; `g2a status PIPELINE --json` lists the tasks"));
        };
        match self.store.events(task) {
            Ok(events) => ControlReply::Logs(TaskLog {
                task: task.clone(),
                state: t.state.name().to_string(),
                attempt: t.attempt,
                live: self.sched.live(task).map(|(p, m)| format!("{:.0}% {m}", p * 100.0)),
                events,
            }),
            Err(e) => ControlReply::Refused(e.to_string()),
        }
    }

    /// Which task made an artifact.
    fn lineage(&self, id: &protocol::ArtifactId) -> ControlReply {
        match self.store.lineage(id) {
            Ok(Some(l)) => ControlReply::Lineage(l),
            Ok(None) => ControlReply::Refused(format!(
                "no lineage for artifact {id}: no completed task registered it (uploads by hand have none)"
            )),
            Err(e) => ControlReply::Refused(e.to_string()),
        }
    }
}

/// Group commit: writes are numbered under the scheduler lock; a caller waits until a flush
/// that began after its write has finished. The first waiter flushes for everyone who wrote
/// before it started (one disk sync for many calls); the others sleep until it is done.
#[derive(Default)]
struct GroupCommit {
    /// (last write number, last durable write number, a flush is running)
    state: Mutex<(u64, u64, bool)>,
    done: std::sync::Condvar,
}

impl GroupCommit {
    /// The number of the last write (durable or not).
    fn last(&self) -> u64 {
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner).0
    }

    fn written(&self) -> u64 {
        let mut g = self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        g.0 += 1;
        g.0
    }

    fn wait_durable(&self, seq: u64, store: &SledStore) -> Result<(), ServiceError> {
        let mut g = self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        loop {
            if g.1 >= seq {
                return Ok(());
            }
            if !g.2 {
                g.2 = true;
                let target = g.0;
                drop(g);
                let flushed = store.flush();
                g = self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                g.2 = false;
                if flushed.is_ok() {
                    g.1 = g.1.max(target);
                }
                self.done.notify_all();
                flushed?;
                continue;
            }
            g = self.done.wait(g).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }
}

/// How many times the coordinator asks a live worker for its info before it gives up (the
/// waits between asks double from 250 ms: about 16 s in all, besides the asks' timeouts).
const WORKER_INFO_ASKS: u32 = 7;

/// What every handler shares.
struct Shared {
    core: Mutex<Core>,
    /// A handle on the same database, flushed outside the lock.
    flusher: SledStore,
    blobs: Artifacts,
    metrics: Metrics,
    token: String,
    cluster: String,
    group_commit: bool,
    commits: GroupCommit,
}

impl Shared {
    /// Runs one event; returns its reply once its changes are durable.
    fn apply(&self, event: Event) -> Result<Reply, ServiceError> {
        let mut replies = self.apply_all(vec![event])?;
        replies.pop().ok_or_else(|| ServiceError::Zenoh("the scheduler gave no reply".into()))
    }

    /// Runs events in order under one hold of the lock; returns their replies once all their
    /// changes are durable (one wait for the group commit, however many events).
    fn apply_all(&self, events: Vec<Event>) -> Result<Vec<Reply>, ServiceError> {
        let started = Instant::now();
        let (replies, seq) = {
            let mut core = self.core.lock().map_err(|_| ServiceError::Zenoh("coordinator state is poisoned".into()))?;
            let mut replies = Vec::with_capacity(events.len());
            let mut seq: Option<u64> = None;
            for event in events {
                let (reply, changes) = core.sched.handle(now_ms(), event);
                self.metrics.observe(&changes);
                replies.push(reply);
                if changes.is_empty() {
                    // A reply that changes nothing was still judged on state that may not be
                    // durable yet (a lease just expired, say): it waits for the writes before it.
                    if self.group_commit {
                        seq = seq.max(Some(self.commits.last()).filter(|s| *s > 0));
                    }
                    continue;
                }
                let Core { sched, store } = &mut *core;
                store.write(sched.state(), &changes)?;
                if self.group_commit {
                    seq = Some(self.commits.written());
                } else {
                    store.flush()?;
                    self.metrics.store_commit_seconds.observe(started.elapsed().as_secs_f64());
                }
            }
            (replies, seq)
        };
        if let Some(seq) = seq {
            self.commits.wait_durable(seq, &self.flusher)?;
            self.metrics.store_commit_seconds.observe(started.elapsed().as_secs_f64());
        }
        Ok(replies)
    }

    fn status(&self, only: Option<&str>) -> Option<StatusView> {
        Some(self.core.lock().ok()?.status(only))
    }

    fn workers(&self) -> Option<Vec<WorkerView>> {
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

    fn logs(&self, task: &TaskId) -> ControlReply {
        self.core.lock().map_or_else(|_| poisoned(), |core| core.logs(task))
    }

    fn artifacts(&self) -> ControlReply {
        // Outside the scheduler lock: the folder walk must not hold up leases and heartbeats,
        // and lineage reads need only a handle on the database (sled is safe to share).
        artifact_views(&self.blobs, &self.flusher)
            .map_or_else(|e| ControlReply::Refused(e.to_string()), ControlReply::Artifacts)
    }

    fn control(&self, payload: &[u8]) -> ControlReply {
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
                eprintln!("coordinator: refused a mutating call with a wrong cluster token");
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
    fn report_call(&self, payload: &[u8]) -> Vec<u8> {
        let (call, bytes) = match msg::decode_with_bytes::<msg::ReportCall>(payload) {
            Ok(x) => x,
            Err(e) => return msg::encode(&msg::ReportReply { ack: Ack::Refused(e.to_string()), next: None }),
        };
        let mut report = call.report;
        if let Err(e) = self.store_inline(&call.inline, bytes)
            && matches!(report.outcome, msg::Outcome::Completed(_))
        {
            report.outcome = msg::Outcome::Failed(e);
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
                eprintln!("coordinator: store commit failed: {e}");
                Vec::new()
            }
        }
    }

    /// Stores the outputs whose bytes came with a report, each checked against its id.
    fn store_inline(&self, inline: &[msg::InlineOutput], bytes: &[u8]) -> Result<(), String> {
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
    fn checked_report(&self, mut r: msg::Report) -> Event {
        if let msg::Outcome::Completed(outputs) = &r.outcome
            && let Some(missing) = outputs.iter().find(|id| !self.blobs.contains(id))
        {
            r.outcome = msg::Outcome::Failed(format!(
                "output {missing} is not in the artifact store; outputs must be uploaded before the report"
            ));
        }
        Event::Report(r)
    }

    fn blob_put(&self, payload: &[u8]) -> BlobPutReply {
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

    fn blob_get(&self, payload: &[u8]) -> Vec<u8> {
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
    fn service_discovery(&self) -> serde_json::Value {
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

fn poisoned() -> ControlReply {
    ControlReply::Refused("coordinator state is poisoned".into())
}

/// Opens a coordinator's store folder (`db`, the sled database; `blobs`, the uploaded
/// artifacts): what [`Service::start`] serves, and what tools read while no coordinator runs.
/// sled locks the database, so this fails while a coordinator has it open.
pub fn open_store(dir: &std::path::Path) -> Result<(SledStore, Artifacts), ServiceError> {
    let store = SledStore::open(&dir.join("db"))?;
    let blobs = Artifacts::new(
        BlobStore::open(&dir.join("blobs"))?,
        store.tree(crate::blobs::SMALL_TREE)?,
        store.path().to_path_buf(),
    );
    Ok((store, blobs))
}

/// The scheduler restarted from the state `store` holds (a new one for an empty store).
fn restored(store: &SledStore, cfg: crate::Config) -> Result<Scheduler, ServiceError> {
    Ok(match store.load()? {
        Some(state) => Scheduler::restore(cfg, state, now_ms()),
        None => Scheduler::new(cfg),
    })
}

/// A store folder that no coordinator is serving, answering the calls that change nothing
/// (status, logs, lineage, the artifact list) as its coordinator would, from the state it
/// left: what `g2a report --store` and `g2a artifacts ... --store` read a stopped cluster
/// with. The scheduler's state is never written back; opening does what opening a store
/// always does (the version record of a new database, clearing `blobs/tmp` of uploads that
/// no coordinator can still be making, since the reader holds the database's lock).
pub struct StoreReader {
    core: Core,
    blobs: Artifacts,
}

impl StoreReader {
    /// Opens `dir` (see [`open_store`]; refused while a coordinator holds it) and restores
    /// the scheduler's state from it.
    pub fn open(dir: &std::path::Path) -> Result<Self, ServiceError> {
        let (store, blobs) = open_store(dir)?;
        let sched = restored(&store, crate::Config::default())?;
        Ok(StoreReader { core: Core { sched, store }, blobs })
    }

    /// The store's artifacts.
    pub fn artifacts(&self) -> &Artifacts {
        &self.blobs
    }

    /// The answer to a call that reads; a call that would change the cluster (or asks about
    /// live workers) is refused, naming the running coordinator it needs.
    pub fn call(&self, call: &Control) -> ControlReply {
        match call {
            Control::Status { pipeline } => ControlReply::Status(self.core.status(pipeline.as_deref())),
            Control::Logs { task } => self.core.logs(task),
            Control::Lineage { id } => self.core.lineage(id),
            Control::Artifacts => artifact_views(&self.blobs, &self.core.store)
                .map_or_else(|e| ControlReply::Refused(e.to_string()), ControlReply::Artifacts),
            // Not the call itself in the message: some carry the cluster token.
            _ => ControlReply::Refused(
                "this call needs a running coordinator; a store folder answers status, logs, lineage and the artifact list"
                    .into(),
            ),
        }
    }
}

/// Every stored artifact, sorted by id, with its size and the task that made it (none for
/// uploads by hand): `g2a artifacts ls`, from the cluster or from a store folder.
pub fn artifact_views(blobs: &Artifacts, store: &SledStore) -> Result<Vec<ArtifactView>, crate::blobs::BlobError> {
    Ok(blobs
        .list()?
        .into_iter()
        .map(|(id, size_bytes)| {
            let producer = store.lineage(&id).ok().flatten().map(|l| l.task);
            ArtifactView { id, size_bytes, producer }
        })
        .collect())
}

/// A running coordinator; dropping it stops nothing, call [`Service::close`].
pub struct Service {
    session: zenoh::Session,
    threads: Vec<std::thread::JoinHandle<()>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    http: Option<telemetry::HttpServer>,
}

/// Serving threads per queryable: enough for calls from many workers to share a flush.
const THREADS_PER_ENDPOINT: usize = 4;

impl Service {
    /// Opens the store, restarts the scheduler from it, and starts serving.
    pub fn start(cfg: ServiceConfig) -> Result<Self, ServiceError> {
        let (store, blobs) = open_store(&cfg.store)?;
        let sched = restored(&store, cfg.scheduler.clone())?;
        let shared = Arc::new(Shared {
            flusher: store.clone(),
            core: Mutex::new(Core { sched, store }),
            blobs,
            metrics: Metrics::new(&cfg.cluster),
            token: cfg.token.clone(),
            cluster: cfg.cluster.clone(),
            group_commit: cfg.group_commit,
            commits: GroupCommit::default(),
        });
        let zc = zenoh_config(cfg.zenoh_config.as_ref(), "router", &cfg.listen, &cfg.connect)?;
        let session = zenoh::open(zc).wait().map_err(zerr)?;
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut threads = Vec::new();
        let c = &cfg.cluster;
        let spawn = |name: String, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new().name(name).spawn(f).map_err(|e| ServiceError::Zenoh(e.to_string()))
        };

        // Request/reply endpoints: each decodes, applies, replies.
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
                            eprintln!("coordinator: bad lease request ({n} so far): {e}");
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

        // Liveliness: a token appears when a worker joins and vanishes when it dies; a
        // joined worker is then asked what it is, off the liveliness thread.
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
                            eprintln!("coordinator: store commit failed: {e}");
                        }
                    }
                }),
            )?);
        }
        {
            let (shared, session, cluster) = (shared.clone(), session.clone(), cfg.cluster.clone());
            threads.push(spawn(
                "g2a-coord-worker-info".into(),
                Box::new(move || {
                    // A worker that gave no answer is asked again, later each time, while its
                    // token is alive: just after it joins (or on a loaded host) its info
                    // queryable may not be reachable within the timeout, and without its info
                    // it has no metrics address (no Prometheus target) in `g2a workers`.
                    let mut again: Vec<(String, u32, Instant)> = Vec::new();
                    loop {
                        let due = again.iter().enumerate().min_by_key(|(_, r)| r.2).map(|(i, r)| (i, r.2));
                        let (worker, attempt) = match due {
                            None => match ask_rx.recv() {
                                Ok(worker) => (worker, 0),
                                Err(_) => break,
                            },
                            Some((i, at)) => match ask_rx.recv_timeout(at.saturating_duration_since(Instant::now())) {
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
                            .get(keys::worker_info(&cluster, &worker))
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
                                eprintln!("coordinator: worker {worker} gets no work: {problem}");
                                let _ = shared.apply(Event::WorkerUnreadable { worker, problem });
                            }
                            None if attempt + 1 < WORKER_INFO_ASKS => {
                                let wait = Duration::from_millis(250 << attempt);
                                again.push((worker, attempt + 1, Instant::now() + wait));
                            }
                            None => eprintln!(
                                "coordinator: worker {worker} did not say what it is ({WORKER_INFO_ASKS} asks); it is known from its lease requests only"
                            ),
                        }
                    }
                }),
            )?);
        }
        {
            let (shared, stop) = (shared.clone(), stop.clone());
            let tick = Duration::from_millis(cfg.tick_ms.max(10));
            threads.push(spawn(
                "g2a-coord-tick".into(),
                Box::new(move || {
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        std::thread::sleep(tick);
                        if let Err(e) = shared.apply(Event::Tick) {
                            eprintln!("coordinator: store commit failed: {e}");
                        }
                    }
                }),
            )?);
        }
        let http = match &cfg.http {
            Some(addr) => Some(telemetry::HttpServer::start(addr, "g2a-coord-http", http_routes(shared.clone()))?),
            None => None,
        };
        Ok(Service { session, threads, stop, http })
    }

    /// Where the HTTP side listens, if it does.
    pub fn http_addr(&self) -> Option<std::net::SocketAddr> {
        self.http.as_ref().map(telemetry::HttpServer::addr)
    }

    /// Stops serving.
    pub fn close(self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(h) = self.http {
            h.close();
        }
        let _ = self.session.close().wait();
        for t in self.threads {
            let _ = t.join();
        }
    }
}

/// The web dashboard's files, compiled in: it loads nothing from anywhere else.
const DASHBOARD_HTML: &str = include_str!("../../dashboards/web/index.html");
const DASHBOARD_JS: &str = include_str!("../../dashboards/web/app.js");
const DASHBOARD_CSS: &str = include_str!("../../dashboards/web/style.css");

/// The largest artifact `/api/json/{id}` serves (records and manifests, not episodes).
const JSON_LIMIT: u64 = 16 << 20;

impl Shared {
    /// Pipelines with their specs (the stage DAG) for the dashboard.
    fn pipelines_json(&self) -> serde_json::Value {
        let Ok(core) = self.core.lock() else { return serde_json::Value::Null };
        let list: Vec<serde_json::Value> = core
            .sched
            .state()
            .pipelines
            .iter()
            .map(
                |(name, p)| serde_json::json!({"name": name, "revision": p.revision, "order": p.order, "spec": p.spec}),
            )
            .collect();
        serde_json::Value::Array(list)
    }

    /// Artifacts made by tasks of `kind`, with their producing task.
    fn outputs_json(&self, kind: &str) -> serde_json::Value {
        let Ok(list) = self.blobs.list() else { return serde_json::Value::Null };
        let Ok(core) = self.core.lock() else { return serde_json::Value::Null };
        let out: Vec<serde_json::Value> = list
            .into_iter()
            .filter_map(|(id, size)| {
                let l = core.store.lineage(&id).ok().flatten()?;
                (l.kind == kind)
                    .then(|| serde_json::json!({"id": id, "task": l.task, "size_bytes": size, "at_ms": l.at_ms}))
            })
            .collect();
        serde_json::Value::Array(out)
    }

    /// Table 1 of `pipeline` as the report prints it, from the report crate's one reading of
    /// the store (the markdown report's own): the dashboard shows these cells.
    fn report_json(
        &self,
        pipeline: Option<&String>,
    ) -> Result<axum::Json<serde_json::Value>, (axum::http::StatusCode, String)> {
        use axum::http::StatusCode;
        let name =
            pipeline.ok_or((StatusCode::BAD_REQUEST, "give the pipeline: /api/report?pipeline=NAME".to_string()))?;
        let status = |e: &report::CollectError| match e {
            report::CollectError::NoPipeline(_) | report::CollectError::Empty { .. } => StatusCode::NOT_FOUND,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let r = report::collect(self, name).and_then(|c| c.report(name)).map_err(|e| (status(&e), e.to_string()))?;
        Ok(axum::Json(serde_json::json!({
            "pipeline": name,
            "episodes": r.episodes,
            "generators": r.generators,
            "table1": r.table1_text(),
        })))
    }

    /// A stored artifact's bytes, refused past [`JSON_LIMIT`].
    fn small_artifact(&self, id: &str) -> Result<(protocol::ArtifactId, Vec<u8>), (axum::http::StatusCode, String)> {
        use axum::http::StatusCode;
        let id = protocol::ArtifactId::try_from(id.to_string()).map_err(|e| (StatusCode::BAD_REQUEST, e))?;
        let size = self
            .blobs
            .size(&id)
            .map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
            .ok_or_else(|| (StatusCode::NOT_FOUND, format!("no artifact {id}")))?;
        if size > JSON_LIMIT {
            return Err((
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("artifact {id} is {size} bytes; this endpoint serves records and previews"),
            ));
        }
        let bytes = self.blobs.get(&id).map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
        Ok((id, bytes))
    }

    /// A small JSON artifact's bytes (refused for other artifacts).
    fn json_artifact(&self, id: &str) -> Result<Vec<u8>, (axum::http::StatusCode, String)> {
        let (id, bytes) = self.small_artifact(id)?;
        if serde_json::from_slice::<serde::de::IgnoredAny>(&bytes).is_err() {
            return Err((axum::http::StatusCode::UNSUPPORTED_MEDIA_TYPE, format!("artifact {id} is not JSON")));
        }
        Ok(bytes)
    }

    /// A PNG artifact's bytes (episode previews).
    fn png_artifact(&self, id: &str) -> Result<Vec<u8>, (axum::http::StatusCode, String)> {
        let (id, bytes) = self.small_artifact(id)?;
        if !bytes.starts_with(b"\x89PNG") {
            return Err((axum::http::StatusCode::UNSUPPORTED_MEDIA_TYPE, format!("artifact {id} is not a PNG image")));
        }
        Ok(bytes)
    }
}

/// The live coordinator as the report reads a store: its read calls, and its artifacts.
impl report::Store for Shared {
    fn call(&self, call: &Control) -> Result<ControlReply, Box<dyn std::error::Error + Send + Sync>> {
        Ok(self.control(&msg::encode(call)))
    }

    fn bytes(&self, id: &protocol::ArtifactId) -> Result<Vec<u8>, Box<dyn std::error::Error + Send + Sync>> {
        Ok(self.blobs.get(id)?)
    }
}

fn asset(
    content_type: &'static str,
    body: &'static str,
) -> ([(axum::http::header::HeaderName, &'static str); 2], &'static str) {
    ([(axum::http::header::CONTENT_TYPE, content_type), (axum::http::header::CACHE_CONTROL, "no-cache")], body)
}

fn http_routes(shared: Arc<Shared>) -> axum::Router {
    use axum::extract::{Path, Query};
    use axum::routing::get;
    let (m, sd, st, wk, pl, out, js, rp) = (
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
    );
    let img = shared;
    axum::Router::new()
        .route("/", get(|| async { asset("text/html; charset=utf-8", DASHBOARD_HTML) }))
        .route("/assets/app.js", get(|| async { asset("text/javascript; charset=utf-8", DASHBOARD_JS) }))
        .route("/assets/style.css", get(|| async { asset("text/css; charset=utf-8", DASHBOARD_CSS) }))
        .route(
            "/metrics",
            get(move || {
                let m = m.clone();
                async move {
                    if let Ok(core) = m.core.lock() {
                        m.metrics.refresh(&core.sched);
                    }
                    telemetry::metrics_response(&m.metrics.registry)
                }
            }),
        )
        .route(
            "/sd",
            get(move || {
                let sd = sd.clone();
                async move { axum::Json(sd.service_discovery()) }
            }),
        )
        .route(
            "/api/status",
            get(move || {
                let st = st.clone();
                async move { axum::Json(st.status(None)) }
            }),
        )
        .route(
            "/api/workers",
            get(move || {
                let wk = wk.clone();
                async move { axum::Json(wk.workers()) }
            }),
        )
        .route(
            "/api/pipelines",
            get(move || {
                let pl = pl.clone();
                async move { axum::Json(pl.pipelines_json()) }
            }),
        )
        .route(
            "/api/outputs",
            get(move |Query(q): Query<std::collections::BTreeMap<String, String>>| {
                let out = out.clone();
                async move { axum::Json(out.outputs_json(q.get("kind").map_or("", String::as_str))) }
            }),
        )
        .route(
            "/api/report",
            get(move |Query(q): Query<std::collections::BTreeMap<String, String>>| {
                let rp = rp.clone();
                async move { rp.report_json(q.get("pipeline")) }
            }),
        )
        .route(
            "/api/json/{id}",
            get(move |Path(id): Path<String>| {
                let js = js.clone();
                async move {
                    js.json_artifact(&id).map(|b| ([(axum::http::header::CONTENT_TYPE, "application/json")], b))
                }
            }),
        )
        .route(
            "/api/image/{id}",
            get(move |Path(id): Path<String>| {
                let img = img.clone();
                async move { img.png_artifact(&id).map(|b| ([(axum::http::header::CONTENT_TYPE, "image/png")], b)) }
            }),
        )
}

fn reply_of(shared: &Shared, event: Event, f: impl Fn(Reply) -> Vec<u8>) -> Vec<u8> {
    match shared.apply(event) {
        Ok(r) => f(r),
        // The change is not durable, so it must not be acknowledged.
        Err(e) => {
            eprintln!("coordinator: store commit failed: {e}");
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
