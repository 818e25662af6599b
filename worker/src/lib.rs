//! The gen2act worker daemon: joins the cluster with a Zenoh liveliness token and its
//! capabilities, pulls leases (it never receives a task it did not ask for), runs each in an
//! executor, heartbeats while the executor makes progress, uploads outputs (checked on
//! arrival) and reports the outcome with its fencing attempt.
//!
//! Executors are a trait. This crate ships the test executors (sleep, echo, fail-n, hang,
//! crash, big-output), misbehaving on purpose like the nodes of dora-rs's fault-tolerance
//! tests; the simulator, dataset and training executors wrap `sim_workers` and `trainer`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use protocol::msg::{self, Ack, Heartbeat, Lease, LeaseReply, LeaseRequest, Outcome, Report, keys};
use protocol::{ArtifactId, Capability};
use zenoh::Wait;

pub mod executors;

/// Something that runs one kind of task.
pub trait Executor: Send + Sync {
    /// The stage kind it runs.
    fn kind(&self) -> &str;
    /// Runs one attempt: the lease, its input artifacts' bytes, and a progress callback
    /// (call it at least every few heartbeat periods, or the lease is given up as hung).
    fn run(&self, lease: &Lease, inputs: &[Vec<u8>], progress: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String>;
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
    /// Wait between lease requests when there is no work, milliseconds.
    pub poll_ms: u64,
    /// The Zenoh link lease, milliseconds: how fast a hung (stopped) worker is noticed.
    pub link_lease_ms: u64,
    /// A Zenoh configuration file to start from (TLS, authentication).
    pub zenoh_config: Option<PathBuf>,
}

/// Errors of the worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// Zenoh refused a configuration or failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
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
}

const CALL_TIMEOUT: Duration = Duration::from_secs(5);

/// One request/reply call: the first reply's payload, or `None` when nobody answered.
fn call(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Option<Vec<u8>> {
    let replies = session.get(key).payload(payload).timeout(CALL_TIMEOUT).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            return Some(sample.payload().to_bytes().into_owned());
        }
    }
    None
}

impl Worker {
    /// Connects, declares the liveliness token and starts one thread per slot.
    pub fn start(cfg: WorkerConfig, executors: Vec<Arc<dyn Executor>>) -> Result<Self, WorkerError> {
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
        let session = zenoh::open(zc).wait().map_err(zerr)?;
        let token = session.liveliness().declare_token(keys::worker(&cfg.cluster, &cfg.id)).wait().map_err(zerr)?;
        let stop = Arc::new(AtomicBool::new(false));
        let executors = Arc::new(executors);
        let mut threads = Vec::new();
        for slot in 0..cfg.slots.max(1) {
            let (session, cfg, stop, executors) = (session.clone(), cfg.clone(), stop.clone(), executors.clone());
            threads.push(
                std::thread::Builder::new()
                    .name(format!("g2a-worker-slot-{slot}"))
                    .spawn(move || slot_loop(&session, &cfg, &stop, &executors))
                    .map_err(|e| WorkerError::Zenoh(e.to_string()))?,
            );
        }
        Ok(Worker { session, _token: token, threads, stop })
    }

    /// Stops after the running tasks.
    pub fn close(self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads {
            let _ = t.join();
        }
        let _ = self.session.close().wait();
    }
}

fn slot_loop(session: &zenoh::Session, cfg: &WorkerConfig, stop: &AtomicBool, executors: &[Arc<dyn Executor>]) {
    let request = LeaseRequest { worker: cfg.id.clone(), capabilities: cfg.capabilities.clone(), slots: 1 };
    while !stop.load(Ordering::Relaxed) {
        let lease = call(session, &keys::lease(&cfg.cluster), msg::encode(&request))
            .and_then(|p| msg::decode::<LeaseReply>(&p).ok());
        match lease {
            Some(LeaseReply::Granted(l)) => run_lease(session, cfg, *l, executors),
            _ => std::thread::sleep(Duration::from_millis(cfg.poll_ms)),
        }
    }
}

fn run_lease(session: &zenoh::Session, cfg: &WorkerConfig, lease: Lease, executors: &[Arc<dyn Executor>]) {
    let c = &cfg.cluster;
    let started = Instant::now();
    let last_progress = Arc::new(AtomicU64::new(0));
    let progress_bits = Arc::new(AtomicU64::new(0f64.to_bits()));
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let fenced = Arc::new(AtomicBool::new(false));
    // Heartbeats while the executor makes progress; a refusal means the lease is gone.
    let hb = {
        let (session, lease, cfg) = (session.clone(), lease.clone(), cfg.clone());
        let (last_progress, progress_bits, fenced) = (last_progress.clone(), progress_bits.clone(), fenced.clone());
        std::thread::Builder::new().name("g2a-worker-heartbeat".into()).spawn(move || {
            let period = Duration::from_millis(lease.heartbeat_ms);
            let stall_ms = lease.heartbeat_ms.saturating_mul(6);
            // Wakes every period, and at once when the attempt ends.
            while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) = done_rx.recv_timeout(period) {
                let since =
                    (started.elapsed().as_millis() as u64).saturating_sub(last_progress.load(Ordering::Relaxed));
                if since > stall_ms {
                    continue;
                }
                let h = Heartbeat {
                    worker: cfg.id.clone(),
                    task: lease.task.clone(),
                    attempt: lease.attempt,
                    progress: f64::from_bits(progress_bits.load(Ordering::Relaxed)),
                    message: String::new(),
                };
                if let Some(Ok(Ack::Refused(_))) =
                    call(&session, &keys::heartbeat(&cfg.cluster), msg::encode(&h)).map(|p| msg::decode::<Ack>(&p))
                {
                    fenced.store(true, Ordering::Relaxed);
                    return;
                }
            }
        })
    };
    let outcome = (|| -> Result<Vec<ArtifactId>, String> {
        let exec = executors
            .iter()
            .find(|e| e.kind() == lease.stage.kind)
            .ok_or_else(|| format!("worker {} has no executor for kind `{}`", cfg.id, lease.stage.kind))?;
        let mut inputs = Vec::new();
        for id in &lease.inputs {
            let bytes = call(session, &keys::blob_get(c), msg::encode(id))
                .ok_or_else(|| format!("input {id} could not be fetched"))?;
            if ArtifactId::of(&bytes) != *id {
                return Err(format!(
                    "input {id} arrived corrupted: {}",
                    String::from_utf8_lossy(&bytes[..bytes.len().min(120)])
                ));
            }
            inputs.push(bytes);
        }
        let progress = |p: f64, _: &str| {
            last_progress.store(started.elapsed().as_millis() as u64, Ordering::Relaxed);
            progress_bits.store(p.to_bits(), Ordering::Relaxed);
        };
        progress(0.0, "started");
        let outputs = exec.run(&lease, &inputs, &progress)?;
        let mut ids = Vec::new();
        for bytes in outputs {
            let id = ArtifactId::of(&bytes);
            match call(session, &keys::blob_put(c), msg::encode_blob(&id, &bytes)).map(|p| msg::decode::<Ack>(&p)) {
                Some(Ok(Ack::Ok)) => ids.push(id),
                other => return Err(format!("upload of output {id} failed: {other:?}")),
            }
        }
        Ok(ids)
    })();
    drop(done_tx);
    if let Ok(h) = hb {
        let _ = h.join();
    }
    if fenced.load(Ordering::Relaxed) {
        // Another attempt owns the task now; our result would be refused anyway.
        return;
    }
    let report = Report {
        worker: cfg.id.clone(),
        task: lease.task.clone(),
        attempt: lease.attempt,
        outcome: match outcome {
            Ok(ids) => Outcome::Completed(ids),
            Err(e) => Outcome::Failed(e),
        },
    };
    // A lost reply is retried: the coordinator refuses a duplicate, so at most one counts.
    for _ in 0..20 {
        if call(session, &keys::report(c), msg::encode(&report)).is_some() {
            return;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}
