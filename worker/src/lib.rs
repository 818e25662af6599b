//! The gen2act worker daemon: joins the cluster with a Zenoh liveliness token and answers
//! what it is (capabilities, slots, GPUs, metrics address) when the coordinator asks; pulls
//! leases (it never receives a task it did not ask for); fetches each task's inputs into a
//! content-addressed cache (chunked, checked on arrival, reused across tasks); runs the task
//! in an executor with a fresh working folder; heartbeats while the executor makes progress;
//! uploads checkpoints and large outputs in chunks; reports the outcome, its log lines, its
//! fencing attempt and the bytes of its small outputs. One courier thread sends the finished
//! attempts' reports together with the request for the next leases in one call, while the
//! slots run what it queued ([`courier`]). Serves Prometheus `/metrics`.
//!
//! What it runs is a [`Registry`]: an [`Executor`] per stage kind, and the [`Service`]s it
//! serves besides (the policy server, say). The task kinds themselves live in the crates
//! that own their concepts (`datagen`, `training`, `eval`); this crate ships only the test
//! executors ([`testing`]), the misbehaving ones behind the `faults` feature.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use blobstore::BlobStore;
use protocol::Capability;
use protocol::msg::{self, WorkerInfo, keys};
use zenoh::Wait;

mod context;
mod courier;
mod metrics;
mod outbox;
mod slot;
pub mod testing;
pub mod transfer;

pub use context::{Context, ExecError, Executor, Output, TaskContext};
pub use courier::PREFETCH_BELOW;
pub use metrics::WorkerMetrics;
pub use outbox::waiting_in as outbox_waiting;

/// How to run a worker.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Cluster name.
    pub cluster: String,
    /// Stable worker id (a restarted worker keeps it).
    pub id: String,
    /// Coordinator endpoints (for example `tcp/127.0.0.1:7447`).
    pub connect: Vec<String>,
    /// The cluster token, which its lease requests, uploads and downloads carry.
    pub token: protocol::Token,
    /// What it can run.
    pub capabilities: Vec<Capability>,
    /// Concurrent tasks.
    pub slots: u32,
    /// Leases held ahead of the slots while the attempts are short (a median under
    /// [`PREFETCH_BELOW`]), so that a slot starts its next task without a round trip.
    pub prefetch: u32,
    /// GPUs it has.
    pub gpus: u32,
    /// Wait between lease requests when there is no work, milliseconds.
    pub poll_ms: u64,
    /// The Zenoh link lease, milliseconds: how fast a hung (stopped) worker is noticed.
    pub link_lease_ms: u64,
    /// A Zenoh configuration file to start from (TLS, authentication).
    pub zenoh_config: Option<PathBuf>,
    /// Folder of the download cache and the working folders.
    pub data_dir: PathBuf,
    /// Where to serve Prometheus `/metrics` (`host:port`, port 0 for any); `None` for nowhere.
    pub metrics_http: Option<String>,
}

/// Errors of the worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// Zenoh refused a configuration or failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The cache or working folder cannot be used.
    #[error(transparent)]
    Cache(#[from] blobstore::BlobError),
    /// The metrics endpoint could not start.
    #[error(transparent)]
    Http(#[from] telemetry::HttpError),
    /// Two executors of one kind were registered.
    #[error("two executors of kind `{0}` were registered; a worker runs each kind with one")]
    DuplicateKind(String),
    /// The outbox folder cannot be used.
    #[error("the outbox {} cannot be used: {why}", path.display())]
    Outbox {
        /// The folder.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// A service could not start.
    #[error("service `{name}` cannot start: {why}")]
    Service {
        /// The service.
        name: String,
        /// Why.
        why: String,
    },
}

fn zerr(e: impl std::fmt::Display) -> WorkerError {
    WorkerError::Zenoh(e.to_string())
}

/// Something a worker serves on its session besides its executors (the policy server, say):
/// started before the worker announces itself, closed when it stops.
pub trait Service: Send {
    /// Stops serving.
    fn close(self: Box<Self>);
}

/// What a service starts with: the worker's session, identity, cache and metrics.
pub struct ServiceContext<'a> {
    /// The worker's Zenoh session.
    pub session: &'a zenoh::Session,
    /// The cluster name.
    pub cluster: &'a str,
    /// The worker's id.
    pub worker: &'a str,
    /// The worker's download cache.
    pub cache: &'a BlobStore,
    /// The cluster token, for the service's downloads.
    pub token: &'a protocol::Token,
    /// The worker's metrics.
    pub metrics: &'a WorkerMetrics,
}

/// Starts a service.
pub type StartService = Box<dyn FnOnce(&ServiceContext) -> Result<Box<dyn Service>, String> + Send>;

/// What a worker runs: one executor per stage kind, and its services.
#[derive(Default)]
pub struct Registry {
    executors: BTreeMap<String, Arc<dyn Executor>>,
    services: Vec<(String, StartService)>,
}

impl Registry {
    /// An empty registry.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `executor` for its kind; refuses a second executor of a kind.
    pub fn add(&mut self, executor: Arc<dyn Executor>) -> Result<&mut Self, WorkerError> {
        let kind = executor.kind().to_string();
        if self.executors.contains_key(&kind) {
            return Err(WorkerError::DuplicateKind(kind));
        }
        self.executors.insert(kind, executor);
        Ok(self)
    }

    /// Adds every executor of `executors`.
    pub fn add_all(
        &mut self,
        executors: impl IntoIterator<Item = Arc<dyn Executor>>,
    ) -> Result<&mut Self, WorkerError> {
        for e in executors {
            self.add(e)?;
        }
        Ok(self)
    }

    /// Adds service `name`, started by `start` when the worker starts.
    pub fn service(&mut self, name: &str, start: StartService) -> &mut Self {
        self.services.push((name.to_string(), start));
        self
    }

    /// The kinds it runs, sorted.
    pub fn kinds(&self) -> Vec<String> {
        self.executors.keys().cloned().collect()
    }

    /// The executor of `kind`.
    pub fn get(&self, kind: &str) -> Option<&Arc<dyn Executor>> {
        self.executors.get(kind)
    }
}

/// A running worker.
pub struct Worker {
    session: zenoh::Session,
    ctx: Arc<Ctx>,
    _token: zenoh::liveliness::LivelinessToken,
    _ready: zenoh::pubsub::Subscriber<()>,
    threads: Vec<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    http: Option<telemetry::HttpServer>,
    services: Vec<Box<dyn Service>>,
}

const CALL_TIMEOUT: Duration = Duration::from_secs(5);

/// One request/reply call: the first reply's payload, or `None` when nobody answered.
fn call(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Option<Vec<u8>> {
    call_within(session, key, payload, CALL_TIMEOUT)
}

/// [`call`] with its own timeout.
pub fn call_within(session: &zenoh::Session, key: &str, payload: Vec<u8>, timeout: Duration) -> Option<Vec<u8>> {
    let replies = session.get(key).payload(payload).timeout(timeout).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            return Some(sample.payload().to_bytes().into_owned());
        }
    }
    None
}

/// A worker thread's body, run until the flag is set.
type Loop = fn(&Ctx, &AtomicBool);

/// What the slot threads share.
struct Ctx {
    session: zenoh::Session,
    cfg: WorkerConfig,
    executors: BTreeMap<String, Arc<dyn Executor>>,
    cache: BlobStore,
    metrics: WorkerMetrics,
    /// Finished attempts until the coordinator answers their reports.
    outbox: outbox::Outbox,
    /// The leases the slots run next, and the reports they finished.
    courier: courier::Courier,
}

impl Worker {
    /// Connects, starts the metrics endpoint, declares the liveliness token, answers the
    /// coordinator's info queries, and starts one thread per slot.
    pub fn start(cfg: WorkerConfig, registry: Registry) -> Result<Self, WorkerError> {
        Self::start_with_metrics(cfg, registry, WorkerMetrics::new())
    }

    /// Like [`Worker::start`], with a metrics registry the executors also report into.
    pub fn start_with_metrics(
        cfg: WorkerConfig,
        registry: Registry,
        metrics: WorkerMetrics,
    ) -> Result<Self, WorkerError> {
        let cache = BlobStore::open(&cfg.data_dir.join("cache"))?;
        let http = match &cfg.metrics_http {
            Some(addr) => Some(telemetry::HttpServer::start(
                addr,
                "g2a-worker-http",
                telemetry::metrics_router(metrics.registry.clone()),
            )?),
            None => None,
        };
        metrics.slots.set(i64::from(cfg.slots.max(1)));
        let session = zenoh::open(zenoh_config(&cfg)?).wait().map_err(zerr)?;
        let info = WorkerInfo {
            worker: cfg.id.clone(),
            capabilities: cfg.capabilities.clone(),
            slots: cfg.slots.max(1),
            gpus: cfg.gpus,
            metrics_addr: http.as_ref().map(|h| h.addr().to_string()),
            version: env!("CARGO_PKG_VERSION").to_string(),
            kinds: registry.kinds(),
        };
        // The info queryable exists before the token, so the coordinator's question, asked
        // when the token appears, always finds it.
        let info_q = session.declare_queryable(keys::worker_info(&cfg.cluster, &cfg.id)).wait().map_err(zerr)?;
        let mut threads = vec![
            std::thread::Builder::new()
                .name("g2a-worker-info".into())
                .spawn(move || {
                    while let Ok(q) = info_q.recv() {
                        let _ = q.reply(q.key_expr().clone(), msg::encode(&info)).wait();
                    }
                })
                .map_err(zerr)?,
        ];
        // Services are up before the worker is seen, so whoever sees it can use them.
        let sc = ServiceContext {
            session: &session,
            cluster: &cfg.cluster,
            worker: &cfg.id,
            cache: &cache,
            token: &cfg.token,
            metrics: &metrics,
        };
        let mut services = Vec::new();
        let Registry { executors, services: starts } = registry;
        for (name, start) in starts {
            services.push(start(&sc).map_err(|why| WorkerError::Service { name, why })?);
        }
        let token = session.liveliness().declare_token(keys::worker(&cfg.cluster, &cfg.id)).wait().map_err(zerr)?;
        let stop = Arc::new(AtomicBool::new(false));
        let outbox = outbox::Outbox::open(cfg.data_dir.join("outbox"))
            .map_err(|e| WorkerError::Outbox { path: cfg.data_dir.join("outbox"), why: e.to_string() })?;
        let waiting = outbox.len();
        if waiting > 0 {
            tracing::info!(worker = %cfg.id, "{waiting} finished attempts from before the restart wait in the outbox");
        }
        let ctx = Arc::new(Ctx {
            session: session.clone(),
            cfg: cfg.clone(),
            executors,
            cache,
            metrics,
            outbox,
            courier: courier::Courier::new(),
        });
        // The outbox's resends and the courier, each on a thread of its own.
        let loops: [(&str, Loop); 2] = [
            ("g2a-worker-outbox", |ctx, stop| ctx.outbox.resend_loop(ctx, stop)),
            ("g2a-worker-courier", |ctx, stop| ctx.courier.run(ctx, stop)),
        ];
        for (name, run) in loops {
            let (ctx, stop) = (ctx.clone(), stop.clone());
            threads.push(std::thread::Builder::new().name(name.into()).spawn(move || run(&ctx, &stop)).map_err(zerr)?);
        }
        // Told when tasks become runnable, an idle worker asks at once instead of at its next poll.
        let ready = {
            let ctx = ctx.clone();
            session
                .declare_subscriber(keys::ready(&cfg.cluster))
                .callback(move |_| ctx.courier.poke())
                .wait()
                .map_err(zerr)?
        };
        for slot in 0..cfg.slots.max(1) {
            let (ctx, stop) = (ctx.clone(), stop.clone());
            threads.push(
                std::thread::Builder::new()
                    .name(format!("g2a-worker-slot-{slot}"))
                    .spawn(move || slot::slot_loop(&ctx, slot, &stop))
                    .map_err(zerr)?,
            );
        }
        Ok(Worker { session, ctx, _token: token, _ready: ready, threads, stop, http, services })
    }

    /// Where `/metrics` is served, if it is.
    pub fn metrics_addr(&self) -> Option<std::net::SocketAddr> {
        self.http.as_ref().map(telemetry::HttpServer::addr)
    }

    /// Stops after the running tasks.
    pub fn close(self) {
        self.stop.store(true, Ordering::Relaxed);
        self.ctx.courier.wake_all();
        for s in self.services {
            s.close();
        }
        let _ = self.session.close().wait();
        for t in self.threads {
            let _ = t.join();
        }
        if let Some(h) = self.http {
            h.close();
        }
    }
}

/// The worker's Zenoh configuration: its file, if any, as a client of `connect`, without
/// multicast scouting, with the configured link lease.
fn zenoh_config(cfg: &WorkerConfig) -> Result<zenoh::Config, WorkerError> {
    let mut zc = match &cfg.zenoh_config {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| WorkerError::Zenoh(format!("{}: {e}", p.display())))?,
        None => zenoh::Config::default(),
    };
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    zc.insert_json5("mode", "\"client\"").map_err(zerr)?;
    zc.insert_json5("connect/endpoints", &json(&cfg.connect)).map_err(zerr)?;
    zc.insert_json5("scouting/multicast/enabled", "false").map_err(zerr)?;
    zc.insert_json5("transport/link/tx/lease", &cfg.link_lease_ms.to_string()).map_err(zerr)?;
    zc.insert_json5("transport/link/tx/keep_alive", "4").map_err(zerr)?;
    zc.insert_json5("connect/timeout_ms", "-1").map_err(zerr)?;
    Ok(zc)
}
