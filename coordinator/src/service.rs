//! The coordinator's Zenoh service: one session (router mode by default, so a small cluster
//! needs no separate `zenohd`), queryables for leases, heartbeats, reports, client calls and
//! artifacts, and a liveliness subscriber that learns which workers are alive.
//!
//! Every call runs the state machine and commits its changes to the store (flushed) before
//! the reply is sent. The service uses Zenoh's blocking API on named threads: the state
//! machine and the store are quick and synchronous, and nothing blocks an async executor.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use protocol::msg::{self, Ack, Control, ControlReply, PipelineView, StatusView, TaskView, keys};
use zenoh::Wait;

use crate::blobs::BlobStore;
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
    /// Runs one event and persists what it changed before anyone sees the reply.
    fn apply(&mut self, event: Event) -> Result<Reply, ServiceError> {
        let (reply, changes) = self.sched.handle(now_ms(), event);
        if !changes.is_empty() {
            self.store.commit(self.sched.state(), &changes)?;
        }
        Ok(reply)
    }

    fn status(&self, only: Option<&str>) -> StatusView {
        let st = self.sched.state();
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
                        progress: self.sched.progress(&t.id),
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
                    waiting: self.sched.waiting_reasons(name),
                    tasks,
                }
            })
            .collect();
        StatusView { pipelines, workers: self.sched.workers().keys().cloned().collect() }
    }
}

/// A running coordinator; dropping it stops nothing, call [`Service::close`].
pub struct Service {
    session: zenoh::Session,
    threads: Vec<std::thread::JoinHandle<()>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
}

impl Service {
    /// Opens the store, restarts the scheduler from it, and starts serving.
    pub fn start(cfg: ServiceConfig) -> Result<Self, ServiceError> {
        let store = SledStore::open(&cfg.store.join("db"))?;
        let blobs = BlobStore::open(&cfg.store.join("blobs"))?;
        let sched = match store.load()? {
            Some(state) => Scheduler::restore(cfg.scheduler.clone(), state, now_ms()),
            None => Scheduler::new(cfg.scheduler.clone()),
        };
        let core = Arc::new(Mutex::new(Core { sched, store }));
        let zc = zenoh_config(cfg.zenoh_config.as_ref(), "router", &cfg.listen, &cfg.connect)?;
        let session = zenoh::open(zc).wait().map_err(zerr)?;
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut threads = Vec::new();
        let c = &cfg.cluster;

        // Request/reply endpoints: each decodes, applies, replies.
        type Handler = Box<dyn Fn(&Arc<Mutex<Core>>, &[u8]) -> Vec<u8> + Send>;
        let token = cfg.token.clone();
        let control_blobs = blobs.clone();
        let handlers: Vec<(String, Handler)> = vec![
            (
                keys::lease(c),
                Box::new(|core, p| match msg::decode::<msg::LeaseRequest>(p) {
                    Ok(r) => reply_of(core, Event::LeaseRequest(r), |r| match r {
                        Reply::Lease(l) => msg::encode(&l),
                        _ => msg::encode(&msg::LeaseReply::NoWork),
                    }),
                    Err(e) => {
                        eprintln!("coordinator: bad lease request: {e}");
                        msg::encode(&msg::LeaseReply::NoWork)
                    }
                }),
            ),
            (
                keys::heartbeat(c),
                Box::new(|core, p| ack_call(core, msg::decode::<msg::Heartbeat>(p).map(Event::Heartbeat))),
            ),
            (keys::report(c), Box::new(|core, p| ack_call(core, msg::decode::<msg::Report>(p).map(Event::Report)))),
            (keys::control(c), Box::new(move |core, p| msg::encode(&control(core, &control_blobs, &token, p)))),
        ];
        for (key, handler) in handlers {
            let q = session.declare_queryable(&key).wait().map_err(zerr)?;
            let core = core.clone();
            let stop = stop.clone();
            let name = format!("g2a-coord-{}", key.rsplit('/').next().unwrap_or("q"));
            threads.push(
                std::thread::Builder::new()
                    .name(name)
                    .spawn(move || {
                        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                            let Ok(query) = q.recv() else { return };
                            let payload = query.payload().map(|z| z.to_bytes().into_owned()).unwrap_or_default();
                            let out = handler(&core, &payload);
                            let _ = query.reply(query.key_expr().clone(), out).wait();
                        }
                    })
                    .map_err(|e| ServiceError::Zenoh(e.to_string()))?,
            );
        }

        // Artifacts: uploads are checked against their id; downloads by id.
        let put_q = session.declare_queryable(keys::blob_put(c)).wait().map_err(zerr)?;
        let get_q = session.declare_queryable(keys::blob_get(c)).wait().map_err(zerr)?;
        for (q, is_put) in [(put_q, true), (get_q, false)] {
            let blobs = blobs.clone();
            threads.push(
                std::thread::Builder::new()
                    .name(if is_put { "g2a-coord-blob-put" } else { "g2a-coord-blob-get" }.into())
                    .spawn(move || {
                        while let Ok(query) = q.recv() {
                            let payload = query.payload().map(|z| z.to_bytes().into_owned()).unwrap_or_default();
                            let out = if is_put {
                                match msg::decode_blob(&payload) {
                                    Ok((id, bytes)) => match blobs.put_reader(bytes, Some(&id)) {
                                        Ok(_) => msg::encode(&Ack::Ok),
                                        Err(e) => msg::encode(&Ack::Refused(e.to_string())),
                                    },
                                    Err(e) => msg::encode(&Ack::Refused(e.to_string())),
                                }
                            } else {
                                match msg::decode::<protocol::ArtifactId>(&payload).map(|id| blobs.get(&id)) {
                                    Ok(Ok(bytes)) => bytes,
                                    Ok(Err(e)) => format!("error: {e}").into_bytes(),
                                    Err(e) => format!("error: {e}").into_bytes(),
                                }
                            };
                            let _ = query.reply(query.key_expr().clone(), out).wait();
                        }
                    })
                    .map_err(|e| ServiceError::Zenoh(e.to_string()))?,
            );
        }

        // Liveliness: a token appears when a worker joins and vanishes when it dies.
        let sub = session.liveliness().declare_subscriber(keys::workers(c)).history(true).wait().map_err(zerr)?;
        let prefix = format!("g2a/{c}/workers/");
        {
            let core = core.clone();
            threads.push(
                std::thread::Builder::new()
                    .name("g2a-coord-liveliness".into())
                    .spawn(move || {
                        while let Ok(sample) = sub.recv() {
                            let worker = sample.key_expr().as_str().trim_start_matches(&prefix).to_string();
                            let event = match sample.kind() {
                                zenoh::sample::SampleKind::Put => {
                                    Event::WorkerJoined { worker, capabilities: Vec::new(), slots: 0 }
                                }
                                zenoh::sample::SampleKind::Delete => Event::WorkerLost { worker },
                            };
                            if let Ok(mut core) = core.lock()
                                && let Err(e) = core.apply(event)
                            {
                                eprintln!("coordinator: store commit failed: {e}");
                            }
                        }
                    })
                    .map_err(|e| ServiceError::Zenoh(e.to_string()))?,
            );
        }
        {
            let core = core.clone();
            let stop = stop.clone();
            let tick = Duration::from_millis(cfg.tick_ms.max(10));
            threads.push(
                std::thread::Builder::new()
                    .name("g2a-coord-tick".into())
                    .spawn(move || {
                        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                            std::thread::sleep(tick);
                            if let Ok(mut core) = core.lock()
                                && let Err(e) = core.apply(Event::Tick)
                            {
                                eprintln!("coordinator: store commit failed: {e}");
                            }
                        }
                    })
                    .map_err(|e| ServiceError::Zenoh(e.to_string()))?,
            );
        }
        Ok(Service { session, threads, stop })
    }

    /// Stops serving.
    pub fn close(self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = self.session.close().wait();
        for t in self.threads {
            let _ = t.join();
        }
    }
}

fn reply_of(core: &Arc<Mutex<Core>>, event: Event, f: impl Fn(Reply) -> Vec<u8>) -> Vec<u8> {
    let Ok(mut core) = core.lock() else { return Vec::new() };
    match core.apply(event) {
        Ok(r) => f(r),
        // The change is not durable, so it must not be acknowledged.
        Err(e) => {
            eprintln!("coordinator: store commit failed: {e}");
            Vec::new()
        }
    }
}

fn ack_call(core: &Arc<Mutex<Core>>, event: Result<Event, msg::WireError>) -> Vec<u8> {
    match event {
        Ok(e) => reply_of(core, e, |r| match r {
            Reply::Ack(a) => msg::encode(&a),
            other => msg::encode(&Ack::Refused(format!("unexpected reply {other:?}"))),
        }),
        Err(e) => msg::encode(&Ack::Refused(e.to_string())),
    }
}

fn control(core: &Arc<Mutex<Core>>, blobs: &BlobStore, token: &str, payload: &[u8]) -> ControlReply {
    let call = match msg::decode::<Control>(payload) {
        Ok(c) => c,
        Err(e) => return ControlReply::Refused(e.to_string()),
    };
    let checked = |t: &str| {
        if t == token {
            Ok(())
        } else {
            // Logged without the value.
            eprintln!("coordinator: refused a mutating call with a wrong cluster token");
            Err(ControlReply::Refused("wrong cluster token; pass the cluster's token with --token or G2A_TOKEN".into()))
        }
    };
    let event = match call {
        Control::Status { pipeline } => {
            return match core.lock() {
                Ok(c) => ControlReply::Status(c.status(pipeline.as_deref())),
                Err(_) => ControlReply::Refused("coordinator state is poisoned".into()),
            };
        }
        Control::Workers => {
            return match core.lock() {
                Ok(c) => {
                    ControlReply::Workers(c.sched.workers().keys().map(|w| (w.clone(), c.sched.leases_of(w))).collect())
                }
                Err(_) => ControlReply::Refused("coordinator state is poisoned".into()),
            };
        }
        Control::Artifacts => {
            return match blobs.list() {
                Ok(list) => ControlReply::Artifacts(list),
                Err(e) => ControlReply::Refused(e.to_string()),
            };
        }
        Control::ArtifactGc { token: t } => {
            if let Err(r) = checked(&t) {
                return r;
            }
            // Hold the state lock so no task completes between reading references and removing.
            let Ok(c) = core.lock() else { return ControlReply::Refused("coordinator state is poisoned".into()) };
            return match blobs.gc(&crate::blobs::referenced(c.sched.state())) {
                Ok(r) => ControlReply::Ok(format!(
                    "removed {} artifacts ({} bytes), kept {}",
                    r.removed, r.bytes_freed, r.kept
                )),
                Err(e) => ControlReply::Refused(e.to_string()),
            };
        }
        Control::Submit { token: t, spec } => checked(&t).map(|()| Event::Submit(spec)),
        Control::Cancel { token: t, pipeline } => checked(&t).map(|()| Event::Cancel(pipeline)),
        Control::RetryFailed { token: t, pipeline } => checked(&t).map(|()| Event::RetryFailed(pipeline)),
    };
    let event = match event {
        Ok(e) => e,
        Err(r) => return r,
    };
    let Ok(mut core) = core.lock() else { return ControlReply::Refused("coordinator state is poisoned".into()) };
    match core.apply(event) {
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
