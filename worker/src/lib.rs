//! The gen2act worker daemon: joins the cluster with a Zenoh liveliness token and answers
//! what it is (capabilities, slots, GPUs, metrics address) when the coordinator asks; pulls
//! leases (it never receives a task it did not ask for); fetches each task's inputs into a
//! content-addressed cache (chunked, checked on arrival, reused across tasks); runs the task
//! in an executor with a fresh working folder; heartbeats while the executor makes progress;
//! uploads checkpoints and large outputs in chunks; reports the outcome, its log lines, its
//! fencing attempt and the bytes of its small outputs, and asks for the next lease in the
//! same call (one round trip per task). Serves Prometheus `/metrics`.
//!
//! Executors are a trait. This crate ships the test executors (sleep, echo, fail-n, hang,
//! crash, big-output, checkpointed count), misbehaving on purpose like the nodes of
//! dora-rs's fault-tolerance tests; the simulator, dataset and training executors wrap
//! `sim_workers` and `trainer`.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use blobstore::BlobStore;
use protocol::msg::{
    self, Ack, Heartbeat, InlineOutput, Lease, LeaseReply, LeaseRequest, Outcome, Report, ReportCall, ReportReply,
    WorkerInfo, keys,
};
use protocol::{ArtifactId, Capability};
use zenoh::Wait;

pub mod chain;
pub mod check;
pub mod eval;
pub mod executors;
pub mod generator;
mod metrics;
pub mod planner;
pub mod policy_server;
pub mod sim;
pub mod train;
pub mod transfer;

pub use metrics::WorkerMetrics;

/// What an executor gets for one attempt.
pub struct TaskContext<'a> {
    /// The lease: task, attempt, stage spec, shards, inputs.
    pub lease: &'a Lease,
    /// The stage's parameters, parsed as its kind's.
    pub stage: protocol::Stage,
    /// The slot's working folder, empty when the attempt starts; emptied again once the
    /// outputs are uploaded.
    pub workdir: PathBuf,
    /// The checkpoint an earlier attempt left (verified), to resume from.
    pub resume: Option<PathBuf>,
    progress: &'a (dyn Fn(f64, &str) + Sync),
    checkpoint: &'a (dyn Fn(&Path) -> Result<(), String> + Sync),
    fetch: &'a (dyn Fn(&ArtifactId) -> Result<PathBuf, String> + Sync),
    /// Extra state shared by the worker's executors (a Zenoh session for external services).
    pub session: &'a zenoh::Session,
    /// The cluster name.
    pub cluster: &'a str,
}

impl<'a> TaskContext<'a> {
    /// Reports progress (0 to 1) and a status line; call it at least every few heartbeat
    /// periods, or the lease is given up as hung.
    pub fn progress(&self, done: f64, message: &str) {
        (self.progress)(done, message)
    }

    /// Uploads `file` as this task's checkpoint; a later attempt of the task (after this
    /// worker is lost, say) gets it as [`TaskContext::resume`]. Returns once the coordinator
    /// has recorded it; an error means the lease is gone or the upload failed.
    pub fn checkpoint(&self, file: &Path) -> Result<(), String> {
        (self.checkpoint)(file)
    }

    /// An output made of `bytes`: kept in memory when it is small enough to ride in the
    /// report (no file made and removed per attempt), else written into the working folder
    /// as `name`.
    pub fn output(&self, name: &str, bytes: &[u8]) -> Result<Output, String> {
        if bytes.len() as u64 <= msg::INLINE_OUTPUT_BYTES {
            return Ok(Output::Bytes(bytes.to_vec()));
        }
        let p = self.workdir.join(name);
        std::fs::write(&p, bytes).map_err(|e| format!("writing output {}: {e}", p.display()))?;
        Ok(Output::File(p))
    }

    /// The verified file of artifact `id` (usually one of the lease's inputs), from the
    /// worker's cache or downloaded into it: executors fetch only what they use.
    pub fn fetch(&self, id: &ArtifactId) -> Result<PathBuf, String> {
        (self.fetch)(id)
    }

    /// Input `i` of the lease, fetched.
    pub fn input(&self, i: usize) -> Result<PathBuf, String> {
        let id = self.lease.inputs.get(i).ok_or_else(|| format!("the task has no input {i}"))?;
        self.fetch(id)
    }

    /// The error of an executor handed a stage of another kind than its own (the worker
    /// runs a task with the executor of its kind, so this is a bug).
    pub fn not_mine(&self, kind: &str) -> String {
        format!("internal error: the `{kind}` executor was given a `{}` stage", self.stage.kind())
    }

    /// Reads input `i` into memory.
    pub fn read_input(&self, i: usize) -> Result<Vec<u8>, String> {
        let p = self.input(i)?;
        std::fs::read(&p).map_err(|e| format!("reading input {}: {e}", p.display()))
    }
}

/// One output of an attempt.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// A file, usually in the working folder.
    File(PathBuf),
    /// Bytes in memory (see [`TaskContext::output`]).
    Bytes(Vec<u8>),
}

impl From<PathBuf> for Output {
    fn from(p: PathBuf) -> Self {
        Output::File(p)
    }
}

/// Something that runs one kind of task.
pub trait Executor: Send + Sync {
    /// The stage kind it runs.
    fn kind(&self) -> &str;
    /// Runs one attempt; returns the output files (usually in the working folder), in a
    /// deterministic order.
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, String>;
}

/// How to run a worker.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Cluster name.
    pub cluster: String,
    /// Stable worker id (a restarted worker keeps it).
    pub id: String,
    /// Coordinator endpoints (for example `tcp/127.0.0.1:7447`).
    pub connect: Vec<String>,
    /// What it can run.
    pub capabilities: Vec<Capability>,
    /// Concurrent tasks.
    pub slots: u32,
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
}

fn zerr(e: impl std::fmt::Display) -> WorkerError {
    WorkerError::Zenoh(e.to_string())
}

/// A running worker.
pub struct Worker {
    session: zenoh::Session,
    _token: zenoh::liveliness::LivelinessToken,
    threads: Vec<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    http: Option<telemetry::HttpServer>,
    policy_server: Option<policy_server::PolicyServer>,
}

const CALL_TIMEOUT: Duration = Duration::from_secs(5);
/// Log lines kept per attempt and sent with its report.
const LOG_LINES: usize = 200;

/// One request/reply call: the first reply's payload, or `None` when nobody answered.
fn call(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Option<Vec<u8>> {
    call_within(session, key, payload, CALL_TIMEOUT)
}

/// [`call`] with its own timeout.
pub(crate) fn call_within(session: &zenoh::Session, key: &str, payload: Vec<u8>, timeout: Duration) -> Option<Vec<u8>> {
    let replies = session.get(key).payload(payload).timeout(timeout).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            return Some(sample.payload().to_bytes().into_owned());
        }
    }
    None
}

/// What the slot threads share.
struct Ctx {
    session: zenoh::Session,
    cfg: WorkerConfig,
    executors: Vec<Arc<dyn Executor>>,
    cache: BlobStore,
    metrics: WorkerMetrics,
}

impl Worker {
    /// Connects, starts the metrics endpoint, declares the liveliness token, answers the
    /// coordinator's info queries, and starts one thread per slot.
    pub fn start(cfg: WorkerConfig, executors: Vec<Arc<dyn Executor>>) -> Result<Self, WorkerError> {
        Self::start_with_metrics(cfg, executors, WorkerMetrics::new())
    }

    /// Like [`Worker::start`], with a metrics registry the executors also report into.
    pub fn start_with_metrics(
        cfg: WorkerConfig,
        executors: Vec<Arc<dyn Executor>>,
        metrics: WorkerMetrics,
    ) -> Result<Self, WorkerError> {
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
        let session = zenoh::open(zc).wait().map_err(zerr)?;
        let mut kinds: Vec<String> = executors.iter().map(|e| e.kind().to_string()).collect();
        kinds.sort();
        let info = WorkerInfo {
            worker: cfg.id.clone(),
            capabilities: cfg.capabilities.clone(),
            slots: cfg.slots.max(1),
            gpus: cfg.gpus,
            metrics_addr: http.as_ref().map(|h| h.addr().to_string()),
            version: env!("CARGO_PKG_VERSION").to_string(),
            kinds,
        };
        // The info queryable exists before the token, so the coordinator's question, asked
        // when the token appears, always finds it.
        let info_q = session.declare_queryable(keys::worker_info(&cfg.cluster, &cfg.id)).wait().map_err(zerr)?;
        let stop = Arc::new(AtomicBool::new(false));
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
        // A `policy` worker serves every checkpoint of the cluster under its id.
        let policy_server = if cfg.capabilities.contains(&Capability::Policy) {
            Some(
                policy_server::PolicyServer::start(
                    session.clone(),
                    &cfg.cluster,
                    &cfg.id,
                    cache.clone(),
                    policy_server::ServeSettings::default(),
                    &metrics.registry,
                )
                .map_err(WorkerError::Zenoh)?,
            )
        } else {
            None
        };
        let token = session.liveliness().declare_token(keys::worker(&cfg.cluster, &cfg.id)).wait().map_err(zerr)?;
        let ctx = Arc::new(Ctx { session: session.clone(), cfg: cfg.clone(), executors, cache, metrics });
        for slot in 0..cfg.slots.max(1) {
            let (ctx, stop) = (ctx.clone(), stop.clone());
            threads.push(
                std::thread::Builder::new()
                    .name(format!("g2a-worker-slot-{slot}"))
                    .spawn(move || slot_loop(&ctx, slot, &stop))
                    .map_err(zerr)?,
            );
        }
        Ok(Worker { session, _token: token, threads, stop, http, policy_server })
    }

    /// Where `/metrics` is served, if it is.
    pub fn metrics_addr(&self) -> Option<std::net::SocketAddr> {
        self.http.as_ref().map(telemetry::HttpServer::addr)
    }

    /// Stops after the running tasks.
    pub fn close(self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(p) = self.policy_server {
            p.close();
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

fn slot_loop(ctx: &Ctx, slot: u32, stop: &AtomicBool) {
    let cfg = &ctx.cfg;
    let request = LeaseRequest { worker: cfg.id.clone(), capabilities: cfg.capabilities.clone(), slots: 1 };
    // One heartbeat thread per slot, for the slot's attempts one after the other.
    let (beats, beat_rx) = std::sync::mpsc::channel::<Beat>();
    let beater = {
        let (session, cfg) = (ctx.session.clone(), cfg.clone());
        std::thread::Builder::new()
            .name(format!("g2a-worker-heartbeat-{slot}"))
            .spawn(move || heartbeat_loop(&session, &cfg, &beat_rx))
    };
    if let Err(e) = &beater {
        eprintln!("worker {}: slot {slot} cannot start its heartbeat thread: {e}", cfg.id);
        return;
    }
    // The answer to the lease request that rode on the last report, if any.
    let mut next: Option<LeaseReply> = None;
    // A coordinator of another build answers in a form this one refuses; said once a slot.
    let mut refused_said = false;
    while !stop.load(Ordering::Relaxed) {
        let lease = next.take().or_else(|| {
            let answer = call(&ctx.session, &keys::lease(&cfg.cluster), msg::encode(&request))?;
            match msg::decode::<LeaseReply>(&answer) {
                Ok(reply) => Some(reply),
                Err(e) => {
                    if !refused_said {
                        eprintln!("worker {}: slot {slot} cannot read the coordinator's answer: {e}", cfg.id);
                        refused_said = true;
                    }
                    None
                }
            }
        });
        match lease {
            Some(LeaseReply::Granted(l)) => {
                ctx.metrics.busy.inc();
                let ask = (!stop.load(Ordering::Relaxed)).then(|| request.clone());
                next = run_lease(ctx, slot, &beats, *l, ask);
                ctx.metrics.busy.dec();
            }
            _ => std::thread::sleep(Duration::from_millis(cfg.poll_ms)),
        }
    }
    drop(beats);
    if let Ok(h) = beater {
        let _ = h.join();
    }
}

/// An attempt handed to its slot's heartbeat thread.
struct Beat {
    lease: Lease,
    att: Arc<Attempt>,
    /// Closes when the attempt ends.
    done: std::sync::mpsc::Receiver<()>,
    /// Told when the thread has stopped beating for this attempt.
    finished: std::sync::mpsc::Sender<()>,
}

/// Heartbeats while each attempt makes progress; a refusal means the lease is gone.
fn heartbeat_loop(session: &zenoh::Session, cfg: &WorkerConfig, beats: &std::sync::mpsc::Receiver<Beat>) {
    while let Ok(Beat { lease, att, done, finished }) = beats.recv() {
        let period = Duration::from_millis(lease.heartbeat_ms);
        let stall_ms = lease.heartbeat_ms.saturating_mul(6);
        // Wakes every period, and at once when the attempt ends.
        while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) = done.recv_timeout(period) {
            let since =
                (att.started.elapsed().as_millis() as u64).saturating_sub(att.last_progress_ms.load(Ordering::Relaxed));
            if since > stall_ms {
                continue;
            }
            let h = att.heartbeat(cfg, &lease, None);
            if let Some(Ok(Ack::Refused(_))) =
                call(session, &keys::heartbeat(&cfg.cluster), msg::encode(&h)).map(|p| msg::decode::<Ack>(&p))
            {
                att.fenced.store(true, Ordering::Relaxed);
                break;
            }
        }
        let _ = finished.send(());
    }
}

/// The attempt's state shared with its heartbeat thread.
struct Attempt {
    started: Instant,
    last_progress_ms: AtomicU64,
    progress_bits: AtomicU64,
    message: Mutex<String>,
    log: Mutex<VecDeque<String>>,
    fenced: AtomicBool,
}

impl Attempt {
    fn note(&self, line: String) {
        if let Ok(mut log) = self.log.lock() {
            if log.back() == Some(&line) {
                return;
            }
            if log.len() == LOG_LINES {
                log.pop_front();
            }
            log.push_back(line);
        }
    }

    fn heartbeat(&self, cfg: &WorkerConfig, lease: &Lease, checkpoint: Option<ArtifactId>) -> Heartbeat {
        Heartbeat {
            worker: cfg.id.clone(),
            task: lease.task.clone(),
            attempt: lease.attempt,
            progress: f64::from_bits(self.progress_bits.load(Ordering::Relaxed)),
            message: self.message.lock().map(|m| m.clone()).unwrap_or_default(),
            checkpoint,
        }
    }
}

/// Runs one attempt and reports it; `next`, when given, rides on the report, and the
/// coordinator's answer to it is returned.
fn run_lease(
    ctx: &Ctx,
    slot: u32,
    beats: &std::sync::mpsc::Sender<Beat>,
    lease: Lease,
    next: Option<LeaseRequest>,
) -> Option<LeaseReply> {
    let (session, cfg) = (&ctx.session, &ctx.cfg);
    let c = cfg.cluster.as_str();
    let att = Arc::new(Attempt {
        started: Instant::now(),
        last_progress_ms: AtomicU64::new(0),
        progress_bits: AtomicU64::new(0f64.to_bits()),
        message: Mutex::new(String::new()),
        log: Mutex::new(VecDeque::new()),
        fenced: AtomicBool::new(false),
    });
    // The slot's heartbeat thread beats for this attempt until `done_tx` drops.
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let (finished_tx, finished_rx) = std::sync::mpsc::channel::<()>();
    let beating =
        beats.send(Beat { lease: lease.clone(), att: att.clone(), done: done_rx, finished: finished_tx }).is_ok();
    // The slot's folder, emptied before and after each attempt: a folder made and removed
    // per attempt cost more than the rest of a no-op task (ext4 looks past every recently
    // deleted inode, one by one, each time it allocates a new one).
    let workdir = cfg.data_dir.join("work").join(format!("slot{slot}"));
    let outcome = (|| -> Result<(Vec<ArtifactId>, Inline), String> {
        let exec = ctx
            .executors
            .iter()
            .find(|e| e.kind() == lease.stage.kind)
            .ok_or_else(|| format!("worker {} has no executor for kind `{}`", cfg.id, lease.stage.kind))?;
        // Before anything is fetched: a parameter this build does not read would be ignored.
        let stage = lease.stage.parsed().map_err(|e| {
            format!(
                "worker {} refuses the task: {e}. This worker's build does not take it (the worker was built before \
                 the parameter existed, or the name is wrong): upgrade the worker, or fix or remove the parameter",
                cfg.id
            )
        })?;
        let fetch = |id: &ArtifactId| -> Result<PathBuf, String> {
            let got = transfer::download(session, c, id, &ctx.cache)?;
            ctx.metrics.observe_download(got.hit, got.bytes);
            Ok(got.path)
        };
        let resume = lease.checkpoint.as_ref().map(fetch).transpose()?;
        empty_folder(&workdir).map_err(|e| format!("preparing the working folder {}: {e}", workdir.display()))?;
        let progress = |p: f64, m: &str| {
            att.last_progress_ms.store(att.started.elapsed().as_millis() as u64, Ordering::Relaxed);
            att.progress_bits.store(p.to_bits(), Ordering::Relaxed);
            if let Ok(mut msg) = att.message.lock()
                && *msg != m
            {
                m.clone_into(&mut msg);
                att.note(m.to_string());
            }
        };
        // Names this attempt's uploads: two attempts uploading equal bytes never share a partial file.
        static UPLOADS: AtomicU64 = AtomicU64::new(0);
        let tag = format!("{}-{}-{}", cfg.id, lease.attempt, UPLOADS.fetch_add(1, Ordering::Relaxed));
        let checkpoint = |file: &Path| -> Result<(), String> {
            let (id, bytes) = transfer::upload(session, c, file, &tag)?;
            ctx.metrics.artifact_bytes_out.inc_by(bytes);
            let h = att.heartbeat(cfg, &lease, Some(id.clone()));
            match call(session, &keys::heartbeat(c), msg::encode(&h)).map(|p| msg::decode::<Ack>(&p)) {
                Some(Ok(Ack::Ok)) => {
                    att.note(format!("checkpoint {id}"));
                    Ok(())
                }
                Some(Ok(Ack::Refused(e))) => {
                    att.fenced.store(true, Ordering::Relaxed);
                    Err(format!("checkpoint refused, the lease is gone: {e}"))
                }
                _ => Err("checkpoint not acknowledged: no coordinator answered".into()),
            }
        };
        let task_ctx = TaskContext {
            lease: &lease,
            stage,
            workdir: workdir.clone(),
            resume,
            progress: &progress,
            checkpoint: &checkpoint,
            fetch: &fetch,
            session,
            cluster: c,
        };
        progress(0.0, "started");
        // A panicking executor fails its attempt; it must not take the slot thread with it.
        let outputs =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| exec.run(&task_ctx))).map_err(|p| {
                let what = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                format!("executor `{}` panicked: {what}", lease.stage.kind)
            })??;
        // Small outputs ride in the report; the others (and bytes the report has no room
        // left for, written to the working folder first) are uploaded.
        let mut ids = Vec::new();
        let mut inline = Inline::default();
        for (i, output) in outputs.into_iter().enumerate() {
            let file = match output {
                Output::Bytes(b) => {
                    if let Some(id) = inline.try_push(&b) {
                        ids.push(id);
                        continue;
                    }
                    let file = workdir.join(format!("spilled-output-{i}"));
                    std::fs::write(&file, &b).map_err(|e| format!("writing output {}: {e}", file.display()))?;
                    file
                }
                Output::File(f) => {
                    if let Some(id) = inline.take(&f)? {
                        ids.push(id);
                        continue;
                    }
                    f
                }
            };
            let (id, bytes) = transfer::upload(session, c, &file, &tag)?;
            ctx.metrics.artifact_bytes_out.inc_by(bytes);
            ids.push(id);
        }
        ctx.metrics.artifact_bytes_out.inc_by(inline.bytes.len() as u64);
        Ok((ids, inline))
    })();
    if let Err(e) = empty_folder(&workdir) {
        att.note(format!("emptying the working folder {}: {e}", workdir.display()));
    }
    drop(done_tx);
    if beating {
        let _ = finished_rx.recv();
    }
    let secs = att.started.elapsed().as_secs_f64();
    ctx.metrics.observe_task(&lease.stage.kind, outcome.is_ok(), secs);
    if att.fenced.load(Ordering::Relaxed) {
        // Another attempt owns the task now; our result would be refused anyway.
        return None;
    }
    if let Err(e) = &outcome {
        att.note(format!("error: {e}"));
    }
    let (outcome, inline) = match outcome {
        Ok((ids, inline)) => (Outcome::Completed(ids), inline),
        Err(e) => (Outcome::Failed(e), Inline::default()),
    };
    let report = Report {
        worker: cfg.id.clone(),
        task: lease.task.clone(),
        attempt: lease.attempt,
        outcome,
        log: att.log.lock().map(|l| l.iter().cloned().collect()).unwrap_or_default(),
    };
    let payload = msg::encode_with_bytes(&ReportCall { report, inline: inline.outputs, next }, &inline.bytes);
    // A lost reply is retried: the coordinator refuses a duplicate, so at most one counts.
    for _ in 0..20 {
        if let Some(reply) =
            call(session, &keys::report(c), payload.clone()).and_then(|p| msg::decode::<ReportReply>(&p).ok())
        {
            if let Ack::Refused(e) = &reply.ack {
                eprintln!("worker {}: the report of {} attempt {} was refused: {e}", cfg.id, lease.task, lease.attempt);
            }
            return reply.next;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    None
}

/// Makes `dir` an existing, empty folder, keeping the folder itself.
fn empty_folder(dir: &Path) -> std::io::Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return std::fs::create_dir_all(dir),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let entry = entry?;
        if entry.file_type()?.is_dir() {
            std::fs::remove_dir_all(entry.path())?;
        } else {
            std::fs::remove_file(entry.path())?;
        }
    }
    Ok(())
}

/// The outputs that travel inside a report, and their bytes, concatenated.
#[derive(Default)]
struct Inline {
    outputs: Vec<InlineOutput>,
    bytes: Vec<u8>,
}

impl Inline {
    /// The most bytes the next inline output may have.
    fn room(&self) -> u64 {
        msg::INLINE_REPORT_BYTES.saturating_sub(self.bytes.len() as u64).min(msg::INLINE_OUTPUT_BYTES)
    }

    /// Takes `file` into the report when it is small and the report has room; returns its
    /// id then, `None` when it must be uploaded.
    fn take(&mut self, file: &Path) -> Result<Option<ArtifactId>, String> {
        let len = std::fs::metadata(file).map_err(|e| format!("reading output {}: {e}", file.display()))?.len();
        if len > self.room() {
            return Ok(None);
        }
        let bytes = std::fs::read(file).map_err(|e| format!("reading output {}: {e}", file.display()))?;
        Ok(self.try_push(&bytes))
    }

    /// Takes bytes into the report when it has room; returns their id then.
    fn try_push(&mut self, bytes: &[u8]) -> Option<ArtifactId> {
        (bytes.len() as u64 <= self.room()).then(|| self.push(bytes))
    }

    fn push(&mut self, bytes: &[u8]) -> ArtifactId {
        let id = ArtifactId::of(bytes);
        self.outputs.push(InlineOutput { id: id.clone(), len: bytes.len() as u64 });
        self.bytes.extend_from_slice(bytes);
        id
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_carries_small_outputs_up_to_its_budget() {
        let mut inline = Inline::default();
        let per = msg::INLINE_OUTPUT_BYTES as usize;
        assert_eq!(inline.try_push(&vec![1u8; per + 1]), None, "over the per-output bound");
        let fits = (msg::INLINE_REPORT_BYTES / msg::INLINE_OUTPUT_BYTES) as u8;
        for k in 0..fits {
            let bytes = vec![k; per];
            assert_eq!(inline.try_push(&bytes), Some(ArtifactId::of(&bytes)));
        }
        assert_eq!(inline.try_push(&[9u8]), None, "the report is full");
        assert_eq!(inline.bytes.len() as u64, msg::INLINE_REPORT_BYTES);
        let lens: Vec<u64> = inline.outputs.iter().map(|o| o.len).collect();
        assert_eq!(lens, vec![msg::INLINE_OUTPUT_BYTES; usize::from(fits)]);
    }
}
