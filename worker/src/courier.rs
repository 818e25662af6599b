//! The worker's one caller for leases and reports. Slots take leases from its queue and hand
//! it their finished attempts; it sends the waiting reports together in one call, with a
//! request for as many leases as the worker has room for riding on it (one round trip and one
//! commit for all of them), and keeps the queue filled while the slots run. So a slot never
//! waits for the coordinator between two tasks that the queue already holds, and a worker of
//! many slots makes one call where it made one a slot.
//!
//! Room is the worker's slots, plus a prefetch of leases held ahead while its attempts are
//! short ([`PREFETCH_BELOW`]): a queued lease of a long task would keep it from a worker that
//! frees first, so long tasks get none. A queued lease heartbeats while it waits, and goes
//! when its heartbeat is refused (the coordinator gave it away). An idle worker asks again
//! every poll, and at once when the coordinator publishes that tasks became runnable.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use protocol::msg::{self, Ack, Heartbeat, Lease, LeaseReply, LeaseRequest, ReportCall, keys};

use crate::outbox::Waiting;
use crate::{Ctx, call};

/// Attempts whose median run is under this are short: the worker then holds its prefetch.
pub const PREFETCH_BELOW: Duration = Duration::from_millis(100);
/// How many of the last attempts' run times the median is taken over.
const RECENT: usize = 16;
/// How often the courier looks at its queued leases' heartbeats when it has nothing else to do.
const LOOK_EVERY: Duration = Duration::from_millis(50);

/// The queue between the slots and the courier.
pub(crate) struct Courier {
    state: Mutex<Queue>,
    /// A lease was queued (or the worker stops): for the slots.
    leased: Condvar,
    /// A report waits, or a slot took a lease: for the courier.
    work: Condvar,
}

#[derive(Default)]
struct Queue {
    /// Granted and not yet started.
    leases: VecDeque<Queued>,
    /// Attempts the slots hold.
    running: usize,
    /// Finished attempts whose reports the courier sends next.
    reports: Vec<Waiting>,
    /// Run times of the last attempts, milliseconds.
    recent_ms: VecDeque<u64>,
    /// The coordinator said tasks became runnable: ask now, whatever the poll's wait.
    poked: bool,
}

impl Queue {
    /// How many more leases the worker has room for: its slots, and its prefetch while its
    /// attempts are short, less what it holds.
    fn room(&self, slots: usize, prefetch: usize) -> usize {
        let mut recent: Vec<u64> = self.recent_ms.iter().copied().collect();
        recent.sort_unstable();
        let short = recent.get(recent.len() / 2).is_some_and(|m| *m < PREFETCH_BELOW.as_millis() as u64);
        let capacity = slots + if short { prefetch } else { 0 };
        capacity.saturating_sub(self.running + self.leases.len())
    }

    /// How long until a queued lease is due a heartbeat.
    fn due_heartbeat(&self) -> Duration {
        self.leases
            .iter()
            .map(|l| Duration::from_millis(l.lease.heartbeat_ms).saturating_sub(l.beat.elapsed()))
            .min()
            .unwrap_or(LOOK_EVERY)
    }
}

struct Queued {
    lease: Lease,
    /// When it last heartbeat (or was granted).
    beat: Instant,
}

impl Courier {
    pub(crate) fn new() -> Self {
        Courier { state: Mutex::new(Queue::default()), leased: Condvar::new(), work: Condvar::new() }
    }

    fn lock(&self) -> MutexGuard<'_, Queue> {
        // Its holders run no code that can panic between its updates.
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The next lease to run, once there is one; `None` once `stop` is set.
    pub(crate) fn take(&self, stop: &AtomicBool) -> Option<Lease> {
        let mut q = self.lock();
        loop {
            if stop.load(Ordering::Relaxed) {
                return None;
            }
            if let Some(next) = q.leases.pop_front() {
                q.running += 1;
                self.work.notify_one();
                return Some(next.lease);
            }
            q = self.leased.wait_timeout(q, Duration::from_millis(100)).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    /// A slot's attempt ended after `ran`: `report` (held in the outbox) is sent next, or
    /// nothing when the attempt's result is gone (fenced, or not kept).
    pub(crate) fn finished(&self, report: Option<Waiting>, ran: Duration) {
        let mut q = self.lock();
        q.running = q.running.saturating_sub(1);
        if q.recent_ms.len() == RECENT {
            q.recent_ms.pop_front();
        }
        q.recent_ms.push_back(ran.as_millis() as u64);
        q.reports.extend(report);
        self.work.notify_one();
    }

    /// Tasks became runnable ([`protocol::msg::keys::ready`]): the next request goes now.
    pub(crate) fn poke(&self) {
        self.lock().poked = true;
        self.work.notify_one();
    }

    /// Wakes every slot waiting for a lease (the worker stops).
    pub(crate) fn wake_all(&self) {
        self.leased.notify_all();
        self.work.notify_all();
    }

    /// Sends reports and lease requests until `stop`.
    pub(crate) fn run(&self, ctx: &Ctx, stop: &AtomicBool) {
        let cfg = &ctx.cfg;
        let base = LeaseRequest {
            worker: cfg.id.clone(),
            capabilities: cfg.capabilities.clone(),
            slots: 0,
            token: cfg.token.clone(),
            request: 0,
            capacity: 0,
        };
        // A request whose answer never came is sent again with its id, so the coordinator
        // answers with the leases it may have granted it.
        let mut unanswered: Option<LeaseRequest> = None;
        // No lease is asked for before this (the coordinator had no work, or refused us).
        let mut quiet_until = Instant::now();
        // A coordinator of another build, or one that refuses this worker, is said once.
        let mut said = false;
        while !stop.load(Ordering::Relaxed) {
            let (reports, ask) = {
                let mut q = self.lock();
                ctx.metrics.queued.set(q.leases.len() as i64);
                if std::mem::take(&mut q.poked) {
                    quiet_until = Instant::now();
                }
                let room = q.room(cfg.slots.max(1) as usize, cfg.prefetch as usize);
                let n = q.reports.len().min(msg::MAX_LEASES_PER_REQUEST as usize);
                let reports: Vec<Waiting> = q.reports.drain(..n).collect();
                let asking = room > 0 && (!reports.is_empty() || Instant::now() >= quiet_until);
                if reports.is_empty() && !asking {
                    let due = q.due_heartbeat();
                    let wait = quiet_until.saturating_duration_since(Instant::now()).min(LOOK_EVERY).min(due);
                    let mut q = self
                        .work
                        .wait_timeout(q, wait.max(Duration::from_millis(1)))
                        .unwrap_or_else(|e| e.into_inner())
                        .0;
                    if std::mem::take(&mut q.poked) {
                        quiet_until = Instant::now();
                    }
                    drop(q);
                    self.beat_queued(ctx);
                    continue;
                }
                let ask = asking.then(|| {
                    unanswered.take().unwrap_or_else(|| LeaseRequest {
                        slots: room as u32,
                        capacity: (q.running + q.leases.len() + room) as u32,
                        request: request_id(),
                        ..base.clone()
                    })
                });
                (reports, ask)
            };
            let answer = if reports.is_empty() {
                self.lease_call(ctx, ask.clone())
            } else {
                self.report_call(ctx, &reports, ask.clone())
            };
            match answer {
                Answer::None => {
                    // Nobody answered: the reports wait in the outbox, and the request is
                    // asked again with its id.
                    for w in &reports {
                        ctx.outbox.sync(w.name());
                        ctx.outbox.release(w.name());
                    }
                    if !reports.is_empty() {
                        tracing::info!(worker = %cfg.id, "no coordinator answered {} reports: they wait in the outbox", reports.len());
                    }
                    unanswered = ask;
                    quiet_until = Instant::now() + Duration::from_millis(cfg.poll_ms);
                }
                Answer::Unreadable(e) => {
                    for w in &reports {
                        ctx.outbox.release(w.name());
                    }
                    if !said {
                        tracing::warn!(worker = %cfg.id, "cannot read the coordinator's answer: {e}");
                        said = true;
                    }
                    quiet_until = Instant::now() + Duration::from_millis(cfg.poll_ms.max(1000));
                }
                Answer::Replied { acks, next } => {
                    for (i, w) in reports.iter().enumerate() {
                        ctx.outbox.answered(w, acks.get(i));
                        ctx.outbox.release(w.name());
                    }
                    match next {
                        Some(LeaseReply::Granted(leases)) => {
                            let mut q = self.lock();
                            let now = Instant::now();
                            q.leases.extend(leases.into_iter().map(|lease| Queued { lease, beat: now }));
                            self.leased.notify_all();
                        }
                        Some(LeaseReply::Refused(why)) => {
                            if !said {
                                tracing::error!(worker = %cfg.id, "the coordinator gives this worker no work: {why}");
                                said = true;
                            }
                            quiet_until = Instant::now() + Duration::from_millis(cfg.poll_ms.max(1000));
                        }
                        Some(LeaseReply::NoWork) => quiet_until = Instant::now() + Duration::from_millis(cfg.poll_ms),
                        None => {}
                    }
                }
            }
            self.beat_queued(ctx);
        }
        self.wake_all();
    }

    /// Heartbeats each queued lease that is due; one whose heartbeat is refused leaves the
    /// queue (the coordinator gave its task away).
    fn beat_queued(&self, ctx: &Ctx) {
        let due: Vec<Lease> = {
            let q = self.lock();
            q.leases
                .iter()
                .filter(|l| l.beat.elapsed() >= Duration::from_millis(l.lease.heartbeat_ms))
                .map(|l| l.lease.clone())
                .collect()
        };
        for lease in due {
            let h = Heartbeat {
                worker: ctx.cfg.id.clone(),
                task: lease.task.clone(),
                attempt: lease.attempt,
                secret: lease.secret.clone(),
                progress: 0.0,
                message: "queued".into(),
                checkpoint: None,
            };
            let answer =
                call(&ctx.session, &keys::heartbeat(&ctx.cfg.cluster), msg::encode(&h)).map(|p| msg::decode::<Ack>(&p));
            let mut q = self.lock();
            let at = q.leases.iter().position(|l| l.lease.task == lease.task && l.lease.attempt == lease.attempt);
            match (answer, at) {
                (Some(Ok(Ack::Refused(why))), Some(i)) => {
                    tracing::info!(task = %lease.task, attempt = lease.attempt, "a queued lease is gone: {why}");
                    q.leases.remove(i);
                }
                (Some(Ok(Ack::Ok)), Some(i)) => q.leases[i].beat = Instant::now(),
                _ => {}
            }
        }
    }

    /// A lease request on its own.
    fn lease_call(&self, ctx: &Ctx, ask: Option<LeaseRequest>) -> Answer {
        let Some(ask) = ask else { return Answer::Replied { acks: Vec::new(), next: None } };
        match call(&ctx.session, &keys::lease(&ctx.cfg.cluster), msg::encode(&ask)) {
            None => Answer::None,
            Some(p) => match msg::decode::<LeaseReply>(&p) {
                Ok(next) => Answer::Replied { acks: Vec::new(), next: Some(next) },
                Err(e) => Answer::Unreadable(e.to_string()),
            },
        }
    }

    /// Reports (held in the outbox) in one call, with `ask` riding on it.
    fn report_call(&self, ctx: &Ctx, reports: &[Waiting], ask: Option<LeaseRequest>) -> Answer {
        let mut items = Vec::with_capacity(reports.len());
        let mut bytes = Vec::new();
        for w in reports {
            match ctx.outbox.item(&ctx.cfg, w) {
                Some((item, b)) => {
                    items.push(item);
                    bytes.extend_from_slice(b);
                }
                // Not uploaded yet (the slot hands over only what it uploaded): left to the
                // outbox's thread, which uploads it first.
                None => return Answer::None,
            }
        }
        let payload = msg::encode_with_bytes(&ReportCall { reports: items, next: ask }, &bytes);
        match call(&ctx.session, &keys::report(&ctx.cfg.cluster), payload) {
            None => Answer::None,
            Some(p) => match msg::decode::<msg::ReportReply>(&p) {
                Ok(r) => {
                    ctx.metrics.artifact_bytes_out.inc_by(bytes.len() as u64);
                    Answer::Replied { acks: r.acks, next: r.next }
                }
                Err(e) => Answer::Unreadable(e.to_string()),
            },
        }
    }
}

/// What a call came to.
enum Answer {
    /// No coordinator answered.
    None,
    /// An answer this build cannot read.
    Unreadable(String),
    /// The reports' acknowledgements in order, and the answer to the lease request.
    Replied { acks: Vec<Ack>, next: Option<LeaseReply> },
}

/// A lease request id no other request of this worker has had, nor (but by a chance of
/// one in 2^64) one of another incarnation of a worker of the same name.
fn request_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    static NEXT: std::sync::OnceLock<AtomicU64> = std::sync::OnceLock::new();
    let next = NEXT.get_or_init(|| {
        // A random start: std's hasher keys are drawn from the operating system.
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u32(std::process::id());
        AtomicU64::new(h.finish())
    });
    // 0 means "no id"; skip it.
    match next.fetch_add(1, Ordering::Relaxed) {
        0 => next.fetch_add(1, Ordering::Relaxed),
        n => n,
    }
}
