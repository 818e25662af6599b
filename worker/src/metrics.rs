//! The worker's Prometheus metrics; executors register theirs in the same registry.

use telemetry::prometheus::{HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry};

/// Every metric a worker exports.
#[derive(Clone)]
pub struct WorkerMetrics {
    /// The registry `/metrics` serves; executors may add theirs.
    pub registry: Registry,
    /// Task slots.
    pub slots: IntGauge,
    /// Slots running a task.
    pub busy: IntGauge,
    /// Finished attempts whose reports no coordinator has answered yet.
    pub outbox: IntGauge,
    /// Leases granted and not yet started: the prefetch at work.
    pub queued: IntGauge,
    tasks: IntCounterVec,
    task_seconds: HistogramVec,
    /// Artifact bytes uploaded.
    pub artifact_bytes_out: IntCounter,
    artifact_bytes_in: IntCounter,
    cache_hits: IntCounter,
    cache_misses: IntCounter,
}

impl WorkerMetrics {
    /// Registers the worker's metrics in a new registry.
    pub fn new() -> Self {
        let registry = Registry::new();
        let gauge = |name: &str, help: &str| telemetry::gauge(&registry, name, help);
        let counter = |name: &str, help: &str| telemetry::counter(&registry, name, help);
        let tasks = telemetry::register(
            &registry,
            IntCounterVec::new(
                Opts::new("g2a_worker_tasks_total", "Attempts this worker ran, by kind and outcome"),
                &["kind", "outcome"],
            ),
        );
        let task_seconds = telemetry::register(
            &registry,
            HistogramVec::new(
                HistogramOpts::new("g2a_worker_task_duration_seconds", "Seconds per attempt on this worker")
                    .buckets(telemetry::TASK_SECONDS_BUCKETS.to_vec()),
                &["kind"],
            ),
        );
        WorkerMetrics {
            slots: gauge("g2a_worker_slots", "Task slots of this worker"),
            busy: gauge("g2a_worker_slots_busy", "Slots running a task"),
            outbox: gauge("g2a_worker_outbox_attempts", "Finished attempts waiting in the outbox for the coordinator"),
            queued: gauge("g2a_worker_queued_leases", "Leases granted and not yet started (the prefetch)"),
            artifact_bytes_out: counter("g2a_worker_artifact_bytes_out_total", "Artifact bytes uploaded"),
            artifact_bytes_in: counter("g2a_worker_artifact_bytes_in_total", "Artifact bytes downloaded"),
            cache_hits: counter("g2a_worker_cache_hits_total", "Inputs found in the download cache"),
            cache_misses: counter("g2a_worker_cache_misses_total", "Inputs downloaded"),
            tasks,
            task_seconds,
            registry,
        }
    }

    pub(crate) fn observe_download(&self, hit: bool, bytes: u64) {
        if hit {
            self.cache_hits.inc();
        } else {
            self.cache_misses.inc();
            self.artifact_bytes_in.inc_by(bytes);
        }
    }

    pub(crate) fn observe_task(&self, kind: &str, ok: bool, secs: f64) {
        self.tasks.with_label_values(&[kind, if ok { "completed" } else { "failed" }]).inc();
        self.task_seconds.with_label_values(&[kind]).observe(secs);
    }
}

impl Default for WorkerMetrics {
    fn default() -> Self {
        Self::new()
    }
}
