//! One slot's life: lease requests, each attempt with its heartbeats, outputs and report.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use protocol::ArtifactId;
use protocol::msg::{self, Ack, Heartbeat, Lease, keys};

use crate::{Ctx, ExecError, Output, TaskContext, WorkerConfig, call, outbox, transfer};

/// Log lines kept per attempt and sent with its report.
const LOG_LINES: usize = 200;

pub(crate) fn slot_loop(ctx: &Ctx, slot: u32, stop: &AtomicBool) {
    let cfg = &ctx.cfg;
    // One heartbeat thread per slot, for the slot's attempts one after the other.
    let (beats, beat_rx) = std::sync::mpsc::channel::<Beat>();
    let beater = {
        let (session, cfg) = (ctx.session.clone(), cfg.clone());
        std::thread::Builder::new()
            .name(format!("g2a-worker-heartbeat-{slot}"))
            .spawn(move || heartbeat_loop(&session, &cfg, &beat_rx))
    };
    if let Err(e) = &beater {
        tracing::error!(worker = %cfg.id, slot, "cannot start the slot's heartbeat thread: {e}");
        return;
    }
    while let Some(lease) = ctx.courier.take(stop) {
        ctx.metrics.busy.inc();
        let started = Instant::now();
        let report = run_lease(ctx, slot, &beats, lease);
        ctx.courier.finished(report, started.elapsed());
        ctx.metrics.busy.dec();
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
            // An executor without progress for two deadlines is taken for hung: its
            // heartbeats stop, so its lease expires. Uploads after it returns, however long,
            // keep theirs (they give up by themselves when no coordinator answers).
            if since > stall_ms && !att.executor_done.load(Ordering::Relaxed) {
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
    /// The executor has returned: what follows (keeping the outcome, uploading the outputs)
    /// is the worker's own work, which the stall check does not judge.
    executor_done: AtomicBool,
}

impl Attempt {
    /// Records progress `p` and status line `m` (a new line goes into the log).
    fn progress(&self, p: f64, m: &str) {
        self.last_progress_ms.store(self.started.elapsed().as_millis() as u64, Ordering::Relaxed);
        self.progress_bits.store(p.to_bits(), Ordering::Relaxed);
        if let Ok(mut msg) = self.message.lock()
            && *msg != m
        {
            m.clone_into(&mut msg);
            self.note(m.to_string());
        }
    }

    /// One line of the attempt's log: a `tracing` event (in the attempt's span, so it carries
    /// the task, attempt, worker and stage), and a line of the log its report carries.
    fn note(&self, line: String) {
        if let Ok(mut log) = self.log.lock() {
            if log.back() == Some(&line) {
                return;
            }
            tracing::info!(target: "worker::task", "{line}");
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
            secret: lease.secret.clone(),
            progress: f64::from_bits(self.progress_bits.load(Ordering::Relaxed)),
            message: self.message.lock().map(|m| m.clone()).unwrap_or_default(),
            checkpoint,
        }
    }
}

/// Runs one attempt and keeps its outcome in the outbox, its outputs uploaded; returns the
/// entry (held) whose report the courier sends next, or `None` when there is none to send
/// now (the attempt was fenced, its outcome was lost, or its uploads wait for a coordinator,
/// and the outbox's thread sends it later).
fn run_lease(ctx: &Ctx, slot: u32, beats: &std::sync::mpsc::Sender<Beat>, lease: Lease) -> Option<outbox::Waiting> {
    // Every line of the attempt, the executor's included, is in this span.
    let span = tracing::info_span!(
        "attempt",
        task = %lease.task,
        attempt = lease.attempt,
        worker = %ctx.cfg.id,
        stage = %lease.stage.name,
        kind = %lease.stage.kind,
    );
    let _entered = span.enter();
    let att = Arc::new(Attempt {
        started: Instant::now(),
        last_progress_ms: AtomicU64::new(0),
        progress_bits: AtomicU64::new(0f64.to_bits()),
        message: Mutex::new(String::new()),
        log: Mutex::new(VecDeque::new()),
        fenced: AtomicBool::new(false),
        executor_done: AtomicBool::new(false),
    });
    // The slot's heartbeat thread beats for this attempt until `done_tx` drops.
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let (finished_tx, finished_rx) = std::sync::mpsc::channel::<()>();
    let beating =
        beats.send(Beat { lease: lease.clone(), att: att.clone(), done: done_rx, finished: finished_tx }).is_ok();
    // The slot's folder, emptied before and after each attempt: a folder made and removed
    // per attempt cost more than the rest of a no-op task (ext4 looks past every recently
    // deleted inode, one by one, each time it allocates a new one).
    let workdir = ctx.cfg.data_dir.join("work").join(format!("slot{slot}"));
    let outcome = run_attempt(ctx, &lease, &att, &workdir);
    att.executor_done.store(true, Ordering::Relaxed);
    let secs = att.started.elapsed().as_secs_f64();
    ctx.metrics.observe_task(&lease.stage.kind, outcome.is_ok(), secs);
    if let Err(e) = &outcome {
        att.note(format!("error ({}): {e}", e.kind().as_str()));
    }
    // On disk before anything is sent, and its uploads made while the heartbeats go on.
    let log = att.log.lock().map(|l| l.iter().cloned().collect()).unwrap_or_default();
    let mut entry = ctx.outbox.put(&lease, outcome, log, &workdir).or_else(|e| {
        att.note(format!("the outcome could not be kept on disk: {e}"));
        let log = att.log.lock().map(|l| l.iter().cloned().collect()).unwrap_or_default();
        ctx.outbox.put(&lease, Err(e), log, &workdir)
    });
    let mut uploaded = true;
    if let Ok(w) = &mut entry
        && w.uploads()
    {
        att.progress(1.0, "uploading outputs");
        uploaded = ctx.outbox.upload_held(ctx, w);
    }
    if let Err(e) = empty_folder(&workdir) {
        att.note(format!("emptying the working folder {}: {e}", workdir.display()));
    }
    drop(done_tx);
    if beating {
        let _ = finished_rx.recv();
    }
    let waiting = match entry {
        Ok(w) => w,
        Err(e) => {
            tracing::error!("the attempt's outcome was not kept, and is lost: {e}");
            return None;
        }
    };
    if att.fenced.load(Ordering::Relaxed) {
        // Another attempt owns the task now; our result would be refused anyway.
        ctx.outbox.drop_entry(waiting.name());
        ctx.outbox.release(waiting.name());
        return None;
    }
    if !uploaded {
        att.note("no coordinator took the outputs: the attempt waits in the outbox".into());
        ctx.outbox.sync(waiting.name());
        ctx.outbox.release(waiting.name());
        return None;
    }
    Some(waiting)
}

/// The attempt itself: the executor of the lease's kind, run on its parsed stage with its
/// inputs fetched on demand; then its outputs, inline or uploaded.
fn run_attempt(ctx: &Ctx, lease: &Lease, att: &Attempt, workdir: &Path) -> Result<Vec<Output>, ExecError> {
    let (session, cfg) = (&ctx.session, &ctx.cfg);
    let c = cfg.cluster.as_str();
    let exec = ctx.executors.get(&lease.stage.kind).ok_or_else(|| {
        ExecError::Worker(format!("worker {} has no executor for kind `{}`", cfg.id, lease.stage.kind))
    })?;
    // Before anything is fetched: a parameter this build does not read would be ignored.
    let stage = lease.stage.parsed().map_err(|e| {
        ExecError::Worker(format!(
            "worker {} refuses the task: {e}. This worker's build does not take it (the worker was built before \
             the parameter existed, or the name is wrong): upgrade the worker, or fix or remove the parameter",
            cfg.id
        ))
    })?;
    let fetch = |id: &ArtifactId| -> Result<PathBuf, ExecError> {
        let got = transfer::download(session, c, id, &ctx.cache, &cfg.token)?;
        ctx.metrics.observe_download(got.hit, got.bytes);
        Ok(got.path)
    };
    let resume = lease.checkpoint.as_ref().map(fetch).transpose()?;
    empty_folder(workdir).map_err(|e| ExecError::storage("preparing the working folder", workdir, e))?;
    let progress = |p: f64, m: &str| att.progress(p, m);
    // Names this attempt's uploads: two attempts uploading equal bytes never share a partial file.
    static UPLOADS: AtomicU64 = AtomicU64::new(0);
    let tag = format!("{}-{}-{}", cfg.id, lease.attempt, UPLOADS.fetch_add(1, Ordering::Relaxed));
    let checkpoint = |file: &Path| checkpoint(ctx, lease, att, file, &tag);
    let task_ctx = TaskContext {
        lease,
        stage,
        workdir: workdir.to_path_buf(),
        resume,
        progress: &progress,
        checkpoint: &checkpoint,
        fetch: &fetch,
        session,
        cluster: c,
        token: &cfg.token,
    };
    progress(0.0, "started");
    // A panicking executor fails its attempt; it must not take the slot thread with it.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| exec.run(&task_ctx))).map_err(|p| {
        let what = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        ExecError::Failed(format!("executor `{}` panicked: {what}", lease.stage.kind))
    })?
}

/// What entitles this attempt's uploads: its lease.
fn grant(cfg: &WorkerConfig, lease: &Lease) -> msg::UploadGrant {
    msg::UploadGrant::Lease {
        worker: cfg.id.clone(),
        task: lease.task.clone(),
        attempt: lease.attempt,
        secret: lease.secret.clone(),
    }
}

/// Uploads `file` as the attempt's checkpoint and records it with a heartbeat.
fn checkpoint(ctx: &Ctx, lease: &Lease, att: &Attempt, file: &Path, tag: &str) -> Result<(), ExecError> {
    let (session, cfg) = (&ctx.session, &ctx.cfg);
    let c = cfg.cluster.as_str();
    let (id, bytes) = transfer::upload(session, c, file, tag, &grant(cfg, lease))?;
    ctx.metrics.artifact_bytes_out.inc_by(bytes);
    let h = att.heartbeat(cfg, lease, Some(id.clone()));
    match call(session, &keys::heartbeat(c), msg::encode(&h)).map(|p| msg::decode::<Ack>(&p)) {
        Some(Ok(Ack::Ok)) => {
            att.note(format!("checkpoint {id}"));
            Ok(())
        }
        Some(Ok(Ack::Refused(e))) => {
            att.fenced.store(true, Ordering::Relaxed);
            Err(ExecError::Transport(format!("checkpoint refused, the lease is gone: {e}")))
        }
        _ => Err(ExecError::Transport("checkpoint not acknowledged: no coordinator answered".into())),
    }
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
