//! Telemetry shared by the coordinator and the workers: Prometheus registries and their
//! text exposition, and a small HTTP server (axum on its own single-threaded tokio runtime,
//! on a named thread) so that neither daemon runs its scheduling or simulation on an async
//! executor.
//!
//! Metric names follow DESIGN.md: prefix `g2a_`, base units, `_total` counters, no
//! per-episode labels. This crate never knows what the metrics mean.

use std::net::SocketAddr;

pub use prometheus;
use prometheus::core::Collector;
use prometheus::{Encoder, IntCounter, IntGauge, Registry, TextEncoder};

/// Errors of the HTTP side.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// The address is not `host:port`.
    #[error("HTTP address `{0}` is not host:port (for example 127.0.0.1:9464)")]
    Address(String),
    /// Binding failed (the port is taken, say).
    // The io errors are in the messages and not a `source` (which error chains print again).
    #[error("cannot listen for HTTP on {addr}: {cause}; pick another port with --http")]
    Bind {
        /// The address.
        addr: String,
        /// The cause.
        cause: std::io::Error,
    },
    /// The runtime or thread could not start.
    #[error("cannot start the HTTP thread: {0}")]
    Runtime(std::io::Error),
}

/// Duration buckets (seconds) for tasks: 10 ms to about 3 hours.
pub const TASK_SECONDS_BUCKETS: &[f64] =
    &[0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0, 10000.0];

/// Duration buckets (seconds) for quick operations: 50 us to 3 s.
pub const FAST_SECONDS_BUCKETS: &[f64] = &[0.00005, 0.0001, 0.0003, 0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0];

/// The Prometheus text exposition of a registry.
pub fn metrics_text(registry: &Registry) -> String {
    let mut buf = Vec::new();
    // Encoding into memory fails only for malformed metric families, which the registry
    // refuses at registration.
    let _ = TextEncoder::new().encode(&registry.gather(), &mut buf);
    String::from_utf8(buf).unwrap_or_default()
}

/// Registers a metric just defined and returns it. Metric definitions are code: a bad name
/// or a name registered twice is a bug, and panics at start-up with the name.
pub fn register<M: Collector + Clone + 'static>(registry: &Registry, metric: prometheus::Result<M>) -> M {
    let m = metric.unwrap_or_else(|e| panic!("metric definition: {e}"));
    registry.register(Box::new(m.clone())).unwrap_or_else(|e| panic!("metric registration: {e}"));
    m
}

/// Registers a counter.
pub fn counter(registry: &Registry, name: &str, help: &str) -> IntCounter {
    register(registry, IntCounter::new(name, help))
}

/// Registers a gauge.
pub fn gauge(registry: &Registry, name: &str, help: &str) -> IntGauge {
    register(registry, IntGauge::new(name, help))
}

/// The `/metrics` response: the text exposition with its content type.
pub fn metrics_response(registry: &Registry) -> ([(&'static str, &'static str); 1], String) {
    ([("content-type", "text/plain; version=0.0.4")], metrics_text(registry))
}

/// A router serving `GET /metrics` from `registry`.
pub fn metrics_router(registry: Registry) -> axum::Router {
    axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let registry = registry.clone();
            async move { metrics_response(&registry) }
        }),
    )
}

/// A running HTTP server.
pub struct HttpServer {
    addr: SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl HttpServer {
    /// Binds `addr` (port 0 picks a free one) and serves `router` on a thread named `name`.
    pub fn start(addr: &str, name: &str, router: axum::Router) -> Result<Self, HttpError> {
        let sock: SocketAddr = addr.parse().map_err(|_| HttpError::Address(addr.to_string()))?;
        let listener =
            std::net::TcpListener::bind(sock).map_err(|cause| HttpError::Bind { addr: addr.to_string(), cause })?;
        listener.set_nonblocking(true).map_err(HttpError::Runtime)?;
        let bound = listener.local_addr().map_err(HttpError::Runtime)?;
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(HttpError::Runtime)?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                rt.block_on(async move {
                    let Ok(listener) = tokio::net::TcpListener::from_std(listener) else { return };
                    let serve = axum::serve(listener, router).with_graceful_shutdown(async move {
                        let _ = rx.await;
                    });
                    if let Err(e) = serve.await {
                        eprintln!("http server on {bound} stopped: {e}");
                    }
                });
            })
            .map_err(HttpError::Runtime)?;
        Ok(HttpServer { addr: bound, shutdown: Some(tx), thread: Some(thread) })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops serving and waits for the thread.
    pub fn close(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for HttpServer {
    fn drop(&mut self) {
        self.stop();
    }
}
