//! What a `g2a worker` runs, from its capabilities: the registry of its executors and services.

use std::sync::Arc;

use datagen::{Collect, Dataset, Generate, SimMetrics};
use eval::policy_server::{PolicyServer, ServeSettings};
use protocol::Capability;
use training::{Train, TrainMetrics};
use worker::{Registry, WorkerMetrics};

/// The registry of a worker with `caps`: the test executors with `test`; with `sim`, the
/// simulator's `collect`, `generate`, `eval` and `chain`; with `train`, `train` on
/// `train_threads` threads a task; with `policy`, the policy server; `dataset` (cheap
/// bookkeeping) everywhere.
pub fn for_capabilities(
    caps: &[Capability],
    metrics: &WorkerMetrics,
    train_threads: usize,
) -> anyhow::Result<Registry> {
    let mut r = Registry::new();
    if caps.contains(&Capability::Test) {
        r.add_all(worker::testing::test_executors())?;
    }
    let suite = sim_workers::Suite::builtin()?;
    if caps.contains(&Capability::Sim) {
        let m = SimMetrics::new(metrics);
        r.add(Arc::new(Collect::new(suite.clone(), m.clone())))?;
        r.add(Arc::new(Generate::new(suite.clone(), m)))?;
        let em = eval::EvalMetrics::new(metrics);
        r.add(Arc::new(eval::Eval::new(suite.clone(), em.clone())))?;
        r.add(Arc::new(eval::Chain::new(suite.clone(), em)))?;
    }
    if caps.contains(&Capability::Train) {
        r.add(Arc::new(Train::new(suite.clone(), TrainMetrics::new(metrics), train_threads)))?;
    }
    if caps.contains(&Capability::Policy) {
        // It serves every checkpoint of the cluster under the worker's id.
        r.service("policy server", PolicyServer::service(ServeSettings::default()));
    }
    r.add(Arc::new(Dataset::new(suite)))?;
    Ok(r)
}
