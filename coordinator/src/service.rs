//! The coordinator's service: one Zenoh session (router mode by default, so a small cluster
//! needs no separate `zenohd`) with its request/reply endpoints and the liveliness watch of
//! the workers ([`endpoints`]), the HTTP side (`/metrics`, Prometheus service discovery of
//! the workers, the web dashboard and its JSON API, [`http`]), and the read-only calls
//! answered from a stopped cluster's store ([`reader`]). This file holds what they share: the
//! state machine and its store under one lock, with group commit.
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
use protocol::msg::{ControlReply, PipelineView, StatusView, TaskLog, TaskView};
use zenoh::Wait;

mod endpoints;
mod http;
mod reader;

pub use reader::{StoreReader, artifact_views};

use crate::blobs::{Artifacts, BlobStore};
use crate::metrics::Metrics;
use crate::sm::{Changes, Config, Event, Reply, Scheduler, TaskState};
use crate::store::{FaultyStore, SledStore, Store, StoreError, StoreFaults};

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
    /// The cluster token: every lease request, upload and mutating call must carry it.
    pub token: protocol::Token,
    /// Whether read-only calls (status, logs, downloads) are answered without the token:
    /// fine where every endpoint is on loopback, not on a network ([`reads_open_by_default`]).
    pub open_reads: bool,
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
    /// Store writes or flushes that fail on purpose (none but in tests of fail-stop storage).
    pub store_faults: StoreFaults,
    /// The checks a submission meets besides its spec's own ([`protocol::PipelineSpec::validate`]):
    /// the binary's, which know the task suite and the kinds' inputs, so a submission over
    /// the wire meets exactly those `g2a submit` makes.
    pub check: SpecCheck,
    /// What one caller may make the coordinator hold.
    pub limits: Limits,
}

/// The coordinator's bounds on what callers send; each hit is refused or cut, and counted
/// in `g2a_limit_hits_total{limit}`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Limits {
    /// Largest Zenoh message the coordinator takes (a bigger one is dropped by Zenoh).
    pub max_message_bytes: u64,
    /// Largest artifact an upload may announce.
    pub max_artifact_bytes: u64,
    /// Bytes partial uploads may hold in all; an upload that would pass it is refused.
    pub max_pending_upload_bytes: u64,
    /// A partial upload untouched this long is removed (its sender starts over if it returns).
    pub partial_upload_expiry_secs: u64,
    /// Lines of an attempt's log a report may store; the oldest are dropped.
    pub max_log_lines: usize,
    /// Characters of one log line or heartbeat status; the rest is cut.
    pub max_log_line_chars: usize,
    /// Artifact gc keeps every blob younger than this, referenced or not (an output just
    /// uploaded whose report is on its way), seconds.
    pub gc_min_age_secs: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 64 << 20,
            max_artifact_bytes: 64 << 30,
            max_pending_upload_bytes: 16 << 30,
            partial_upload_expiry_secs: 3600,
            max_log_lines: 200,
            max_log_line_chars: 2000,
            gc_min_age_secs: 600,
        }
    }
}

/// `line` cut to `max` characters, saying so.
pub(crate) fn cut_line(line: &str, max: usize) -> Option<String> {
    let mut chars = line.char_indices();
    let (end, _) = chars.nth(max)?;
    Some(format!("{}… ({} bytes cut)", &line[..end], line.len() - end))
}

/// A check of a submitted spec: its problems, one line each; none means it may run.
pub type CheckFn = dyn Fn(&protocol::PipelineSpec) -> Vec<String> + Send + Sync;

/// The checks a coordinator makes of every submission ([`ServiceConfig::check`]).
#[derive(Clone)]
pub struct SpecCheck(pub Arc<CheckFn>);

impl std::fmt::Debug for SpecCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SpecCheck")
    }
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
    /// The coordinator stopped after a store failure (fail-stop) and answers nothing more.
    #[error(
        "the coordinator stopped: {0}. Nothing after the failure was acknowledged; mend the store's disk and \
         start the coordinator again, and it resumes from the store"
    )]
    Halted(String),
}

fn zerr(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(e.to_string())
}

/// Whether a coordinator listening on `listen` serves reads without the token when not told:
/// only when every endpoint is on loopback, where every caller is on this host already.
pub fn reads_open_by_default(listen: &[String]) -> bool {
    listen.iter().all(|e| {
        let addr = e.split_once('/').map_or(e.as_str(), |(_, a)| a);
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h).trim_start_matches('[').trim_end_matches(']');
        host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
    })
}

/// The coordinator's clock, in milliseconds since the Unix epoch as the wall clock read when
/// the process first asked, advanced since by the monotonic clock: a wall-clock step (NTP,
/// an operator) moves no lease deadline or backoff. Times from another run's clock are
/// re-based when a store is restored ([`Scheduler::restore`]).
pub fn now_ms() -> u64 {
    static CLOCK: std::sync::OnceLock<Clock> = std::sync::OnceLock::new();
    CLOCK.get_or_init(|| Clock::starting_at(wall_ms())).now_ms()
}

fn wall_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// A wall-clock reading advanced by the monotonic clock.
struct Clock {
    base_ms: u64,
    started: Instant,
}

impl Clock {
    fn starting_at(wall_ms: u64) -> Self {
        Clock { base_ms: wall_ms, started: Instant::now() }
    }

    fn now_ms(&self) -> u64 {
        self.base_ms.saturating_add(self.started.elapsed().as_millis() as u64)
    }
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

/// Zenoh access control on the coordinator's router: no remote peer may declare a queryable
/// on the coordinator's keys, reply on them or publish on them, so a rogue process cannot
/// receive the calls meant for the coordinator (tokens included), answer them, or speak for
/// it. A configuration file that sets its own `access_control` keeps it, and must include
/// such a rule.
fn guard_coordinator_keys(c: &mut zenoh::Config, cluster: &str) -> Result<(), ServiceError> {
    let set = c.get_json("access_control/enabled").map_err(zerr)?;
    if set.trim() == "true" {
        return Ok(());
    }
    let acl = serde_json::json!({
        "enabled": true,
        "default_permission": "allow",
        "rules": [{
            "id": "g2a-coordinator-keys",
            "messages": ["declare_queryable", "reply", "put"],
            "flows": ["ingress"],
            "permission": "deny",
            "key_exprs": [format!("g2a/{cluster}/coord/**")],
        }],
        "subjects": [{ "id": "g2a-every-peer" }],
        "policies": [{ "id": "g2a-coordinator-only", "rules": ["g2a-coordinator-keys"], "subjects": ["g2a-every-peer"] }],
    });
    c.insert_json5("access_control", &acl.to_string()).map_err(zerr)
}

struct Core {
    sched: Scheduler,
    store: DynStore,
}

/// The store the service writes through: sled, or sled failing on purpose ([`StoreFaults`]).
type DynStore = Box<dyn Store + Send + Sync>;

impl Core {
    /// The pipelines (or the one named) with their current revision's tasks (only their
    /// counts by state with `counts_only`).
    fn status(&self, only: Option<&str>, counts_only: bool) -> StatusView {
        let sched = &self.sched;
        let st = sched.state();
        let pipelines = st
            .pipelines
            .iter()
            .filter(|(n, _)| only.is_none_or(|o| o == n.as_str()))
            .map(|(name, p)| {
                let current = st.tasks.values().filter(|t| t.id.pipeline == *name && t.id.revision == p.revision);
                let mut counts = std::collections::BTreeMap::new();
                for t in current.clone() {
                    *counts.entry(t.state.name().to_string()).or_insert(0) += 1;
                }
                let tasks: Vec<TaskView> = current
                    .filter(|_| !counts_only)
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
///
/// A failed flush is never tried again: after a failed `fsync` the kernel may have dropped
/// the dirty pages, so a later flush could succeed for data that is gone. Every write not
/// yet durable fails with it, and so does every wait after it (fail-stop).
#[derive(Default)]
struct GroupCommit {
    state: Mutex<Commits>,
    done: std::sync::Condvar,
}

#[derive(Default)]
struct Commits {
    /// The number of the last write, durable or not.
    written: u64,
    /// The number of the last durable write.
    durable: u64,
    /// A flush is running.
    flushing: bool,
    /// The failed flush's error: nothing is durable after it.
    failed: Option<String>,
}

impl GroupCommit {
    fn lock(&self) -> std::sync::MutexGuard<'_, Commits> {
        // Its holders run no code that can panic between its updates.
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The number of the last write (durable or not).
    fn last(&self) -> u64 {
        self.lock().written
    }

    /// Numbers one more write; called under the lock its write was made under.
    fn written(&self) -> u64 {
        let mut g = self.lock();
        g.written += 1;
        g.written
    }

    /// Returns once write `seq` is durable, flushing with `flush` when no flush that began
    /// after it is running; the failed flush's error when it cannot become durable.
    fn wait_durable(&self, seq: u64, flush: impl Fn() -> Result<(), StoreError>) -> Result<(), String> {
        let mut g = self.lock();
        loop {
            if g.durable >= seq {
                return Ok(());
            }
            if let Some(e) = &g.failed {
                return Err(e.clone());
            }
            if !g.flushing {
                g.flushing = true;
                let target = g.written;
                drop(g);
                let flushed = flush();
                g = self.lock();
                g.flushing = false;
                match flushed {
                    Ok(()) => g.durable = g.durable.max(target),
                    Err(e) => g.failed = Some(e.to_string()),
                }
                self.done.notify_all();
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
    flusher: DynStore,
    /// Why the coordinator stopped serving: its first store failure (fail-stop). Its
    /// in-memory state may then be ahead of the disk, so it answers nothing more, and a
    /// restart resumes from what the store holds.
    halted: std::sync::OnceLock<String>,
    blobs: Artifacts,
    /// Orders gc's removals with the calls that make an artifact referenced: a report's
    /// outputs and a heartbeat's checkpoint are checked to be in the store and applied under
    /// its read side, and gc reads the references again and removes under its write side.
    /// So an artifact is either referenced before gc looks again (and kept), or removed
    /// before the call checks it (and the call says it is missing): never referenced and gone.
    gc_guard: std::sync::RwLock<()>,
    /// How long gc waits after its plan and before its removals (tests only: [`StoreFaults`]).
    gc_pause: Duration,
    metrics: Metrics,
    token: protocol::Token,
    /// Lease secrets derive from it ([`crate::auth`]).
    lease_key: crate::auth::LeaseKey,
    open_reads: bool,
    check: SpecCheck,
    limits: Limits,
    cluster: String,
    group_commit: bool,
    commits: GroupCommit,
    /// Tells idle workers that tasks became runnable ([`protocol::msg::keys::ready`]).
    ready: std::sync::OnceLock<zenoh::pubsub::Publisher<'static>>,
}

impl Shared {
    /// Runs one event; returns its reply once its changes are durable.
    fn apply(&self, event: Event) -> Result<Reply, ServiceError> {
        let mut replies = self.apply_all(vec![event])?;
        replies.pop().ok_or_else(|| ServiceError::Zenoh("the scheduler gave no reply".into()))
    }

    /// The state machine and its store, unless the coordinator has stopped.
    fn core(&self) -> Result<std::sync::MutexGuard<'_, Core>, ServiceError> {
        if let Some(why) = self.halted.get() {
            return Err(ServiceError::Halted(why.clone()));
        }
        self.core.lock().map_err(|_| self.halt("a thread panicked while it held the scheduler's state".into()))
    }

    /// Stops serving for good (fail-stop): every call from now on is refused with `why`.
    fn halt(&self, why: String) -> ServiceError {
        let first = self.halted.set(why.clone()).is_ok();
        let stopped = ServiceError::Halted(self.halted.get().cloned().unwrap_or(why));
        if first {
            tracing::error!("{stopped}");
        }
        stopped
    }

    /// Runs events in order under one hold of the lock and writes what they changed in one
    /// store write; returns their replies once it is durable (one wait for the group commit,
    /// however many events). The events of one call are a worker's reports and its next lease
    /// request: one write for all of them costs the lock less than one a report (a sled
    /// transaction's own cost is most of a small write's). A failed write or flush stops the
    /// coordinator ([`Shared::halt`]): the state machine has moved ahead of the disk, and
    /// none of it may be acknowledged or judged on again.
    fn apply_all(&self, events: Vec<Event>) -> Result<Vec<Reply>, ServiceError> {
        let started = Instant::now();
        let (replies, seq, readied) = {
            let mut replies = Vec::with_capacity(events.len());
            let mut written = Changes::default();
            // A reply judged on state that may not be durable yet (a lease just expired,
            // say) waits for the writes before it, even when its event changed nothing. But
            // "no work" promises nothing, whatever the disk holds.
            let mut promises = false;
            let mut readied = false;
            let mut core = self.core()?;
            for event in events {
                let (reply, changes) = core.sched.handle(now_ms(), event);
                self.metrics.observe(&changes);
                let st = core.sched.state();
                readied |= changes
                    .tasks
                    .iter()
                    .any(|id| matches!(st.tasks.get(id).map(|t| &t.state), Some(TaskState::Ready { .. })));
                promises |= changes.is_empty() && !matches!(reply, Reply::Lease(protocol::msg::LeaseReply::NoWork));
                replies.push(reply);
                written.absorb(changes);
            }
            let mut seq = None;
            if !written.is_empty() {
                let Core { sched, store } = &mut *core;
                // Halted under the lock: no other call sees the state this write left behind.
                if let Err(e) = store.write(sched.state(), &written) {
                    return Err(self.halt(format!("a store write failed: {e}")));
                }
                if self.group_commit {
                    seq = Some(self.commits.written());
                } else {
                    if let Err(e) = store.flush() {
                        return Err(self.halt(format!("a store flush failed: {e}")));
                    }
                    self.metrics.store_commit_seconds.observe(started.elapsed().as_secs_f64());
                }
            } else if self.group_commit && promises {
                seq = Some(self.commits.last()).filter(|s| *s > 0);
            }
            (replies, seq, readied)
        };
        if let Some(seq) = seq {
            if let Err(e) = self.commits.wait_durable(seq, || self.flusher.flush()) {
                return Err(self.halt(format!("a store flush failed: {e}")));
            }
            self.metrics.store_commit_seconds.observe(started.elapsed().as_secs_f64());
        }
        // Once durable, as a lease of those tasks would be: idle workers ask now.
        if readied && let Some(p) = self.ready.get() {
            let _ = p.put(Vec::<u8>::new()).wait();
        }
        Ok(replies)
    }
}

/// A refusal that says why the scheduler's state cannot be read.
fn refused(e: &ServiceError) -> ControlReply {
    ControlReply::Refused(e.to_string())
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
fn restored(store: &dyn Store, cfg: crate::Config) -> Result<Scheduler, ServiceError> {
    Ok(match store.load()? {
        Some(state) => Scheduler::restore(cfg, state, now_ms()),
        None => Scheduler::new(cfg),
    })
}

/// Starts a named thread of the service.
fn spawn(name: String, f: Box<dyn FnOnce() + Send>) -> Result<std::thread::JoinHandle<()>, ServiceError> {
    std::thread::Builder::new().name(name).spawn(f).map_err(|e| ServiceError::Zenoh(e.to_string()))
}

/// A running coordinator; dropping it stops nothing, call [`Service::close`].
pub struct Service {
    session: zenoh::Session,
    threads: Vec<std::thread::JoinHandle<()>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    http: Option<telemetry::HttpServer>,
    shared: Arc<Shared>,
}

impl Service {
    /// Opens the store, restarts the scheduler from it, and starts serving.
    pub fn start(cfg: ServiceConfig) -> Result<Self, ServiceError> {
        let (sled, blobs) = open_store(&cfg.store)?;
        let lease_key = sled.lease_key()?;
        let store = FaultyStore::new(sled, cfg.store_faults);
        let sched = restored(&store, cfg.scheduler.clone())?;
        let shared = Arc::new(Shared {
            lease_key,
            open_reads: cfg.open_reads,
            check: cfg.check.clone(),
            limits: cfg.limits.clone(),
            flusher: Box::new(store.clone()),
            halted: std::sync::OnceLock::new(),
            gc_guard: std::sync::RwLock::new(()),
            gc_pause: Duration::from_millis(cfg.store_faults.gc_pause_ms.unwrap_or(0)),
            core: Mutex::new(Core { sched, store: Box::new(store) }),
            blobs,
            metrics: Metrics::new(&cfg.cluster),
            token: cfg.token.clone(),
            cluster: cfg.cluster.clone(),
            group_commit: cfg.group_commit,
            commits: GroupCommit::default(),
            ready: std::sync::OnceLock::new(),
        });
        let mut zc = zenoh_config(cfg.zenoh_config.as_ref(), "router", &cfg.listen, &cfg.connect)?;
        zc.insert_json5("transport/link/rx/max_message_size", &cfg.limits.max_message_bytes.to_string())
            .map_err(zerr)?;
        guard_coordinator_keys(&mut zc, &cfg.cluster)?;
        let session = zenoh::open(zc).wait().map_err(zerr)?;
        let ready = session.declare_publisher(protocol::msg::keys::ready(&cfg.cluster)).wait().map_err(zerr)?;
        let _ = shared.ready.set(ready);
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut threads = Vec::new();
        endpoints::serve(&session, &shared, &cfg.cluster, &stop, &mut threads)?;
        endpoints::watch_workers(&session, &shared, &cfg.cluster, &mut threads)?;
        let (shared2, stop2) = (shared.clone(), stop.clone());
        let tick = Duration::from_millis(cfg.tick_ms.max(10));
        threads.push(spawn(
            "g2a-coord-tick".into(),
            Box::new(move || {
                let mut swept = Instant::now();
                while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
                    std::thread::sleep(tick);
                    match shared2.apply(Event::Tick) {
                        Ok(_) => {}
                        // Said once, when it stopped.
                        Err(ServiceError::Halted(_)) => return,
                        Err(e) => tracing::error!("store commit failed: {e}"),
                    }
                    if swept.elapsed() >= Duration::from_secs(60) {
                        swept = Instant::now();
                        shared2.sweep_partial_uploads();
                    }
                }
            }),
        )?);
        let http = match &cfg.http {
            Some(addr) => {
                Some(telemetry::HttpServer::start(addr, "g2a-coord-http", http::http_routes(shared.clone()))?)
            }
            None => None,
        };
        Ok(Service { session, threads, stop, http, shared })
    }

    /// Why the coordinator stopped serving, once a store failure stopped it: the process
    /// should then exit, so that a restart resumes from the store.
    pub fn halted(&self) -> Option<String> {
        self.shared.halted.get().cloned()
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

#[cfg(test)]
mod tests {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::Duration;

    use super::{Clock, GroupCommit, StoreError, cut_line, reads_open_by_default};

    #[test]
    fn the_clock_moves_with_the_monotonic_clock_whatever_the_wall_clock_does() {
        let at = 1_800_000_000_000;
        let clock = Clock::starting_at(at);
        let first = clock.now_ms();
        std::thread::sleep(Duration::from_millis(20));
        let second = clock.now_ms();
        assert!(first >= at && second >= first + 20, "{at} {first} {second}");
        assert!(second - at < 5_000, "the clock ran ahead of the time that passed: {}", second - at);
    }

    fn failed_flush() -> StoreError {
        StoreError::Backend { path: "db".into(), message: "fsync: input/output error".into() }
    }

    #[test]
    fn a_caller_returns_only_once_a_flush_that_began_after_its_write_has_finished() {
        let commits = GroupCommit::default();
        // The writes made (under the scheduler's lock, which numbers them), and how many of
        // them a finished flush made durable: a flush covers what was written when it began.
        let written = Mutex::new(0u64);
        let durable = AtomicU64::new(0);
        let flushes = AtomicU64::new(0);
        let flush = || {
            let covered = *written.lock().expect("writes");
            std::thread::sleep(Duration::from_millis(2));
            durable.fetch_max(covered, Ordering::SeqCst);
            flushes.fetch_add(1, Ordering::SeqCst);
            Ok(())
        };
        let (threads, calls) = (8, 25);
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| {
                    for _ in 0..calls {
                        let (mine, seq) = {
                            let mut w = written.lock().expect("writes");
                            *w += 1;
                            (*w, commits.written())
                        };
                        commits.wait_durable(seq, flush).expect("flushed");
                        let on_disk = durable.load(Ordering::SeqCst);
                        assert!(on_disk >= mine, "write {mine} acknowledged while only {on_disk} were durable");
                    }
                });
            }
        });
        let n = flushes.load(Ordering::SeqCst);
        assert!(n < threads * calls, "{n} flushes for {} calls: none was shared", threads * calls);
    }

    #[test]
    fn a_failed_flush_fails_every_write_not_yet_durable_and_is_never_tried_again() {
        let commits = GroupCommit::default();
        let tries = AtomicU64::new(0);
        let flush = || match tries.fetch_add(1, Ordering::SeqCst) + 1 {
            2 => Err(failed_flush()),
            _ => Ok(()),
        };
        let first = commits.written();
        commits.wait_durable(first, flush).expect("the first flush succeeds");
        let second = commits.written();
        let e = commits.wait_durable(second, flush).expect_err("the second flush fails");
        assert!(e.contains("input/output error"), "{e}");
        // A flush after a failed fsync could succeed for pages the kernel dropped.
        let third = commits.written();
        let e = commits.wait_durable(third, flush).expect_err("nothing is durable after a failed flush");
        assert!(e.contains("input/output error"), "{e}");
        assert_eq!(tries.load(Ordering::SeqCst), 2, "the failed flush was tried again");
        commits.wait_durable(first, flush).expect("a write made durable before the failure stays so");
    }

    #[test]
    fn a_long_line_is_cut_at_a_character_and_says_how_much_went() {
        assert_eq!(cut_line("short", 10), None);
        assert_eq!(cut_line("abcdef", 6), None);
        assert_eq!(cut_line("abcdefgh", 3).as_deref(), Some("abc… (5 bytes cut)"));
        // Multi-byte characters are never split.
        assert_eq!(cut_line("ééé", 1).as_deref(), Some("é… (4 bytes cut)"));
    }

    #[test]
    fn reads_are_open_by_default_only_when_every_endpoint_is_on_loopback() {
        let open = |e: &[&str]| reads_open_by_default(&e.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        assert!(open(&["tcp/127.0.0.1:7447", "tls/localhost:7448", "tcp/[::1]:7449"]));
        assert!(!open(&["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7448"]), "every interface");
        assert!(!open(&["tcp/10.0.0.5:7447"]));
        assert!(!open(&["tcp/[::]:7447"]));
    }
}
