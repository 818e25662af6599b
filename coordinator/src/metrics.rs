//! The coordinator's Prometheus metrics. Counters and histograms are fed by the changes
//! of every event; the gauges of task states and workers are computed from the scheduler's
//! state when `/metrics` is scraped.

use std::collections::BTreeMap;

use telemetry::prometheus::{
    Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
};

use crate::sm::{Changes, Scheduler, TaskState};

/// The calls whose proofs the coordinator checks (the `call` label of `g2a_auth_refused_total`).
pub const REFUSABLE_CALLS: [&str; 6] = ["lease", "heartbeat", "report", "upload", "download", "control"];

/// The coordinator's limits (the `limit` label of `g2a_limit_hits_total`).
pub const LIMITS: [&str; 5] =
    ["artifact_bytes", "pending_upload_bytes", "partial_upload_expiry", "log_lines", "log_line_chars"];

/// Every metric the coordinator exports.
pub struct Metrics {
    /// The registry `/metrics` serves.
    pub registry: Registry,
    tasks: IntGaugeVec,
    queue_depth: IntGaugeVec,
    pipelines: IntGauge,
    workers_alive: IntGauge,
    worker_slots: IntGauge,
    worker_slots_used: IntGauge,
    task_seconds: HistogramVec,
    tasks_finished: IntCounterVec,
    lease_expiries: IntCounter,
    retries: IntCounter,
    stale: IntCounter,
    repeated: IntCounterVec,
    at_capacity: IntCounter,
    /// Artifact bytes received from workers and clients.
    pub artifact_bytes_in: IntCounter,
    /// Artifact bytes sent to workers and clients.
    pub artifact_bytes_out: IntCounter,
    /// Seconds each store commit (write and flush) took.
    pub store_commit_seconds: Histogram,
    /// Calls refused for a missing or wrong proof (cluster token or lease secret), by call.
    auth_refused: IntCounterVec,
    limit_hits: IntCounterVec,
}

impl Metrics {
    /// Registers every metric, labelled with the cluster.
    pub fn new(cluster: &str) -> Self {
        let registry =
            Registry::new_custom(None, Some([("cluster".to_string(), cluster.to_string())].into())).unwrap_or_default();
        let gauge_vec = |name: &str, help: &str, labels: &[&str]| {
            telemetry::register(&registry, IntGaugeVec::new(Opts::new(name, help), labels))
        };
        let gauge = |name: &str, help: &str| telemetry::gauge(&registry, name, help);
        let counter = |name: &str, help: &str| telemetry::counter(&registry, name, help);
        let task_seconds = telemetry::register(
            &registry,
            HistogramVec::new(
                HistogramOpts::new("g2a_task_duration_seconds", "Seconds from lease to report, per attempt")
                    .buckets(telemetry::TASK_SECONDS_BUCKETS.to_vec()),
                &["kind", "outcome"],
            ),
        );
        let tasks_finished = telemetry::register(
            &registry,
            IntCounterVec::new(
                Opts::new("g2a_task_attempts_total", "Attempts that ended, by executor kind and outcome"),
                &["kind", "outcome"],
            ),
        );
        let store_commit_seconds = telemetry::register(
            &registry,
            Histogram::with_opts(
                HistogramOpts::new("g2a_store_commit_seconds", "Seconds to write and flush one state transition")
                    .buckets(telemetry::FAST_SECONDS_BUCKETS.to_vec()),
            ),
        );
        let metrics = Metrics {
            tasks: gauge_vec("g2a_tasks", "Tasks of current pipeline revisions by state and kind", &["state", "kind"]),
            queue_depth: gauge_vec("g2a_queue_depth", "Runnable tasks waiting for a worker, by kind", &["kind"]),
            pipelines: gauge("g2a_pipelines", "Pipelines known to the coordinator"),
            workers_alive: gauge("g2a_workers_alive", "Workers whose liveliness token is present"),
            worker_slots: gauge("g2a_worker_slots", "Task slots the live workers announced"),
            worker_slots_used: gauge("g2a_worker_slots_used", "Leases held by live workers"),
            lease_expiries: counter(
                "g2a_lease_expiries_total",
                "Leases that expired or whose worker was lost, requeued or failed",
            ),
            retries: counter("g2a_task_retries_total", "Failed attempts requeued for a retry"),
            stale: counter("g2a_stale_reports_refused_total", "Heartbeats and reports refused by fencing"),
            repeated: telemetry::register(
                &registry,
                IntCounterVec::new(
                    Opts::new(
                        "g2a_repeated_calls_total",
                        "Lease requests and reports sent again after a lost reply, answered as the first was, by call",
                    ),
                    &["call"],
                ),
            ),
            at_capacity: counter(
                "g2a_lease_requests_at_capacity_total",
                "Lease requests of a worker that held as many leases as it has slots, given no work",
            ),
            artifact_bytes_in: counter("g2a_artifact_bytes_in_total", "Artifact bytes received"),
            artifact_bytes_out: counter("g2a_artifact_bytes_out_total", "Artifact bytes sent"),
            auth_refused: telemetry::register(
                &registry,
                IntCounterVec::new(
                    Opts::new(
                        "g2a_auth_refused_total",
                        "Calls refused for a missing or wrong cluster token or lease secret, by call",
                    ),
                    &["call"],
                ),
            ),
            limit_hits: telemetry::register(
                &registry,
                IntCounterVec::new(
                    Opts::new(
                        "g2a_limit_hits_total",
                        "Calls refused or cut by one of the coordinator's limits, by limit",
                    ),
                    &["limit"],
                ),
            ),
            task_seconds,
            tasks_finished,
            store_commit_seconds,
            registry,
        };
        // Each call's count exists from the start, at 0: a dashboard's rate is then 0, not empty.
        for call in REFUSABLE_CALLS {
            metrics.auth_refused.with_label_values(&[call]);
        }
        for limit in LIMITS {
            metrics.limit_hits.with_label_values(&[limit]);
        }
        metrics
    }

    /// Counts a call refused for its proof: `call` is lease, heartbeat, report, upload,
    /// download or control.
    pub fn refused(&self, call: &str) {
        self.auth_refused.with_label_values(&[call]).inc();
    }

    /// Counts `n` hits of `limit` (one of [`LIMITS`]).
    pub fn limit_hit(&self, limit: &str, n: u64) {
        self.limit_hits.with_label_values(&[limit]).inc_by(n);
    }

    /// Counts what one event changed.
    pub fn observe(&self, ch: &Changes) {
        self.lease_expiries.inc_by(ch.requeued as u64);
        self.retries.inc_by(ch.retried as u64);
        self.stale.inc_by(ch.stale as u64);
        for (call, n) in [("lease", ch.regranted), ("report", ch.duplicate_reports)] {
            if n > 0 {
                self.repeated.with_label_values(&[call]).inc_by(n as u64);
            }
        }
        self.at_capacity.inc_by(ch.at_capacity as u64);
        for (kind, outcome, secs) in &ch.finished {
            self.task_seconds.with_label_values(&[kind.as_str(), outcome]).observe(*secs);
            // Both outcomes' series exist once a kind's first attempt ends: a panel or an
            // annotation of failures sees the first one as an increase from 0.
            for o in ["completed", "failed"] {
                self.tasks_finished.with_label_values(&[kind.as_str(), o]).inc_by(u64::from(o == *outcome));
            }
        }
    }

    /// Sets the gauges from the scheduler's state (called at scrape time).
    pub fn refresh(&self, sched: &Scheduler) {
        let st = sched.state();
        let mut by: BTreeMap<(&'static str, String), i64> = BTreeMap::new();
        let mut queue: BTreeMap<String, i64> = BTreeMap::new();
        for p in st.pipelines.values() {
            for stage in &p.spec.stages {
                for s in ["blocked", "ready", "leased", "completed", "failed", "cancelled"] {
                    by.entry((s, stage.kind.clone())).or_insert(0);
                }
                queue.entry(stage.kind.clone()).or_insert(0);
            }
        }
        for t in st.tasks.values() {
            let Some(p) = st.pipelines.get(&t.id.pipeline) else { continue };
            if p.revision != t.id.revision {
                continue;
            }
            let Some(stage) = p.spec.stage(&t.id.stage) else { continue };
            *by.entry((t.state.name(), stage.kind.clone())).or_insert(0) += 1;
            if matches!(t.state, TaskState::Ready { .. }) {
                *queue.entry(stage.kind.clone()).or_insert(0) += 1;
            }
        }
        self.tasks.reset();
        for ((state, kind), n) in by {
            self.tasks.with_label_values(&[state, kind.as_str()]).set(n);
        }
        self.queue_depth.reset();
        for (kind, n) in queue {
            self.queue_depth.with_label_values(&[kind.as_str()]).set(n);
        }
        self.pipelines.set(st.pipelines.len() as i64);
        let workers = sched.workers();
        self.workers_alive.set(workers.len() as i64);
        self.worker_slots.set(workers.values().map(|w| i64::from(w.slots)).sum());
        self.worker_slots_used.set(workers.keys().map(|w| sched.leases_of(w) as i64).sum());
    }
}
