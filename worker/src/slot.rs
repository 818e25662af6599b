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
    let beats = Arc::new(Beats::default());
    let beater = {
        let (session, cfg, beats) = (ctx.session.clone(), cfg.clone(), beats.clone());
        std::thread::Builder::new().name(format!("g2a-worker-heartbeat-{slot}")).spawn(move || {
            heartbeat_loop(&cfg.id, &beats, |h| {
                matches!(
                    call(&session, &keys::heartbeat(&cfg.cluster), msg::encode(h)).map(|p| msg::decode::<Ack>(&p)),
                    Some(Ok(Ack::Refused(_)))
                )
            })
        })
    };
    if let Err(e) = &beater {
        tracing::error!(worker = %cfg.id, slot, "cannot start the slot's heartbeat thread: {e}");
        return;
    }
    // Whether the slot's working folder is known empty (emptied after the last attempt).
    let mut clean = false;
    while let Some(lease) = ctx.courier.take(stop) {
        ctx.metrics.busy.inc();
        let started = Instant::now();
        let report = run_lease(ctx, slot, &beats, lease, &mut clean);
        ctx.courier.finished(report, started.elapsed());
        ctx.metrics.busy.dec();
    }
    beats.stop();
    if let Ok(h) = beater {
        let _ = h.join();
    }
}

/// What a slot shares with its heartbeat thread: the attempt it beats for. Handing an
/// attempt over wakes the thread only when it would otherwise sleep past the attempt's first
/// beat (it has nothing to wait for, or waits for a later moment), and taking it back never
/// does, so a stream of short attempts costs it no wake-up at all.
#[derive(Default)]
struct Beats {
    state: Mutex<BeatState>,
    changed: std::sync::Condvar,
}

#[derive(Default)]
struct BeatState {
    /// The attempt beaten for, if any.
    current: Option<Current>,
    /// The thread is in a heartbeat call for `current`'s attempt.
    calling: bool,
    /// How the thread sleeps, when it does.
    sleep: Sleep,
    stop: bool,
}

/// How a slot's heartbeat thread sleeps.
#[derive(Default, Clone, Copy)]
enum Sleep {
    /// It does not.
    #[default]
    Awake,
    /// Until this moment, or until woken.
    Until(Instant),
    /// Until woken.
    Idle,
}

/// An attempt as its heartbeats need it.
struct Current {
    att: Arc<Attempt>,
    task: protocol::TaskId,
    attempt: u32,
    secret: protocol::LeaseSecret,
    period: Duration,
    /// No progress for this long stops the heartbeats (see [`heartbeat_loop`]).
    stall_ms: u64,
    /// When the next heartbeat is due.
    due: Instant,
}

impl Beats {
    fn lock(&self) -> std::sync::MutexGuard<'_, BeatState> {
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The thread beats for `att` of `lease` from now on, the first beat a period after it
    /// started.
    fn start(&self, lease: &Lease, att: &Arc<Attempt>) {
        self.start_for(att, (&lease.task, lease.attempt, &lease.secret), lease.heartbeat_ms);
    }

    /// [`Beats::start`] from the lease's parts.
    fn start_for(
        &self,
        att: &Arc<Attempt>,
        (task, attempt, secret): (&protocol::TaskId, u32, &protocol::LeaseSecret),
        heartbeat_ms: u64,
    ) {
        let period = Duration::from_millis(heartbeat_ms);
        let due = att.started + period;
        let mut s = self.lock();
        s.current = Some(Current {
            att: att.clone(),
            task: task.clone(),
            attempt,
            secret: secret.clone(),
            period,
            stall_ms: heartbeat_ms.saturating_mul(6),
            due,
        });
        if matches!(s.sleep, Sleep::Idle) || matches!(s.sleep, Sleep::Until(t) if t > due) {
            self.changed.notify_all();
        }
    }

    /// The thread beats no more for the current attempt: returns once no heartbeat of it
    /// is on its way.
    fn finish(&self) {
        let mut s = self.lock();
        s.current = None;
        while s.calling {
            s = self.changed.wait(s).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    fn stop(&self) {
        self.lock().stop = true;
        self.changed.notify_all();
    }
}

/// Heartbeats of worker `worker` while each attempt makes progress, each sent by `send`, which
/// says whether the coordinator refused it: a refusal means the lease is gone.
fn heartbeat_loop(worker: &str, beats: &Beats, mut send: impl FnMut(&Heartbeat) -> bool) {
    let mut s = beats.lock();
    loop {
        if s.stop {
            return;
        }
        let now = Instant::now();
        let Some(cur) = s.current.as_mut() else {
            s.sleep = Sleep::Idle;
            s = beats.changed.wait(s).unwrap_or_else(std::sync::PoisonError::into_inner);
            s.sleep = Sleep::Awake;
            continue;
        };
        if now < cur.due {
            let (wait, due) = (cur.due - now, cur.due);
            s.sleep = Sleep::Until(due);
            s = beats.changed.wait_timeout(s, wait).unwrap_or_else(std::sync::PoisonError::into_inner).0;
            s.sleep = Sleep::Awake;
            continue;
        }
        cur.due = now + cur.period;
        let att = cur.att.clone();
        let since =
            (att.started.elapsed().as_millis() as u64).saturating_sub(att.last_progress_ms.load(Ordering::Relaxed));
        // An executor without progress for two deadlines is taken for hung: its heartbeats
        // stop, so its lease expires. Uploads after it returns, however long, keep theirs
        // (they give up by themselves when no coordinator answers).
        if since > cur.stall_ms && !att.executor_done.load(Ordering::Relaxed) {
            continue;
        }
        let h = att.heartbeat(worker, (&cur.task, cur.attempt, &cur.secret), None);
        s.calling = true;
        drop(s);
        let refused = send(&h);
        s = beats.lock();
        s.calling = false;
        if refused {
            att.fenced.store(true, Ordering::Relaxed);
            if s.current.as_ref().is_some_and(|c| Arc::ptr_eq(&c.att, &att)) {
                s.current = None;
            }
        }
        beats.changed.notify_all();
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
    /// An attempt starting now.
    fn new() -> Self {
        Attempt {
            started: Instant::now(),
            last_progress_ms: AtomicU64::new(0),
            progress_bits: AtomicU64::new(0f64.to_bits()),
            message: Mutex::new(String::new()),
            log: Mutex::new(VecDeque::new()),
            fenced: AtomicBool::new(false),
            executor_done: AtomicBool::new(false),
        }
    }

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

    fn heartbeat(
        &self,
        worker: &str,
        (task, attempt, secret): (&protocol::TaskId, u32, &protocol::LeaseSecret),
        checkpoint: Option<ArtifactId>,
    ) -> Heartbeat {
        Heartbeat {
            worker: worker.to_string(),
            task: task.clone(),
            attempt,
            secret: secret.clone(),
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
fn run_lease(ctx: &Ctx, slot: u32, beats: &Beats, lease: Lease, clean: &mut bool) -> Option<outbox::Waiting> {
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
    let att = Arc::new(Attempt::new());
    // The slot's heartbeat thread beats for this attempt until `beats.finish()`.
    beats.start(&lease, &att);
    // The slot's folder, emptied after each attempt, and before one when that failed or the
    // slot is new: a folder made and removed per attempt cost more than the rest of a no-op
    // task (ext4 looks past every recently deleted inode, one by one, each time it allocates
    // a new one).
    let workdir = ctx.cfg.data_dir.join("work").join(format!("slot{slot}"));
    let outcome = run_attempt(ctx, &lease, &att, &workdir, std::mem::take(clean));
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
    match empty_folder(&workdir) {
        Ok(()) => *clean = true,
        Err(e) => att.note(format!("emptying the working folder {}: {e}", workdir.display())),
    }
    beats.finish();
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
/// `clean`: the working folder is known empty.
fn run_attempt(ctx: &Ctx, lease: &Lease, att: &Attempt, workdir: &Path, clean: bool) -> Result<Vec<Output>, ExecError> {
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
    if !clean {
        empty_folder(workdir).map_err(|e| ExecError::storage("preparing the working folder", workdir, e))?;
    }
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
    let h = att.heartbeat(&cfg.id, (&lease.task, lease.attempt, &lease.secret), Some(id.clone()));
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

#[cfg(test)]
mod tests {
    use super::*;

    /// What the fake coordinator saw: each heartbeat's attempt, and when its call began and ended.
    type Sent = Arc<Mutex<Vec<(u32, Instant, Instant)>>>;

    fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
        let until = Instant::now() + Duration::from_secs(5);
        while !done() {
            assert!(Instant::now() < until, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn a_short_attempt_is_not_beaten_for_and_finish_waits_out_a_beat_in_flight() {
        let beats = Arc::new(Beats::default());
        let sent: Sent = Arc::default();
        let refuse = Arc::new(AtomicBool::new(false));
        let thread = {
            let (beats, sent, refuse) = (beats.clone(), sent.clone(), refuse.clone());
            std::thread::spawn(move || {
                heartbeat_loop("w", &beats, |h| {
                    let began = Instant::now();
                    std::thread::sleep(Duration::from_millis(60));
                    sent.lock().expect("sent").push((h.attempt, began, Instant::now()));
                    refuse.load(Ordering::Relaxed)
                })
            })
        };
        let task: protocol::TaskId = "p@1/s/0".parse().expect("task id");
        let secret = protocol::LeaseSecret::from_hash(&blake3::hash(b"secret"));
        let count = || sent.lock().expect("sent").len();

        // Over before its first beat is due (a period after it started): never beaten for.
        let short = Arc::new(Attempt::new());
        beats.start_for(&short, (&task, 1, &secret), 150);
        beats.finish();
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(count(), 0, "a finished attempt was beaten for");

        // A long one is beaten for every period; `finish` returns only once the beat in
        // flight has ended, and none follows.
        let long = Arc::new(Attempt::new());
        long.executor_done.store(true, Ordering::Relaxed);
        beats.start_for(&long, (&task, 2, &secret), 20);
        wait_for("a beat in flight", || beats.lock().calling);
        beats.finish();
        let finished = Instant::now();
        let after = count();
        assert!(after >= 1, "the long attempt got no heartbeat");
        assert!(
            sent.lock().expect("sent").iter().all(|&(a, _, ended)| a == 2 && ended <= finished),
            "a beat outlived finish"
        );
        std::thread::sleep(Duration::from_millis(150));
        assert_eq!(count(), after, "a beat came after finish");

        // A short period after a long one: the thread, asleep until the long attempt's beat,
        // is woken for the short one's first.
        let slow = Arc::new(Attempt::new());
        beats.start_for(&slow, (&task, 4, &secret), 5_000);
        wait_for("the thread asleep until the slow beat", || matches!(beats.lock().sleep, Sleep::Until(_)));
        beats.finish();
        let quick = Arc::new(Attempt::new());
        quick.executor_done.store(true, Ordering::Relaxed);
        let started = Instant::now();
        beats.start_for(&quick, (&task, 5, &secret), 20);
        wait_for("the quick attempt's beat", || sent.lock().expect("sent").iter().any(|&(a, _, _)| a == 5));
        assert!(started.elapsed() < Duration::from_secs(1), "the first beat waited out the slow attempt's period");
        beats.finish();
        let before_refusal = count();

        // Refused: the lease is gone, the attempt is fenced and beaten for no more.
        refuse.store(true, Ordering::Relaxed);
        let fenced = Arc::new(Attempt::new());
        fenced.executor_done.store(true, Ordering::Relaxed);
        beats.start_for(&fenced, (&task, 3, &secret), 20);
        wait_for("the refusal", || fenced.fenced.load(Ordering::Relaxed));
        let refused_at = count();
        assert!(refused_at > before_refusal, "the refused beat was not sent");
        std::thread::sleep(Duration::from_millis(150));
        assert_eq!(count(), refused_at, "beats went on after a refusal");
        beats.finish();

        beats.stop();
        thread.join().expect("the heartbeat thread");
    }
}
