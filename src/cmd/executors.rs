//! Which executors a `g2a worker` runs, from its capabilities.

use std::sync::Arc;

use protocol::Capability;
use worker::sim::{Collect, Dataset, Generate, SimMetrics};
use worker::train::{Train, TrainMetrics};
use worker::{Executor, WorkerMetrics};

/// The executors for a worker with `caps`: the test executors with `test`; with `sim`,
/// the simulator's `collect`, `generate`, `eval` and `chain`; with `train`, `train` on
/// `train_threads` threads a task; `dataset` (cheap bookkeeping) everywhere.
pub fn for_capabilities(
    caps: &[Capability],
    metrics: &WorkerMetrics,
    train_threads: usize,
) -> anyhow::Result<Vec<Arc<dyn Executor>>> {
    let mut out: Vec<Arc<dyn Executor>> = Vec::new();
    if caps.contains(&Capability::Test) {
        out.extend(worker::executors::test_executors());
    }
    let suite = sim_workers::Suite::builtin()?;
    if caps.contains(&Capability::Sim) {
        let m = SimMetrics::new(metrics);
        out.push(Arc::new(Collect::new(suite.clone(), m.clone())));
        out.push(Arc::new(Generate::new(suite.clone(), m)));
        let em = worker::eval::EvalMetrics::new(metrics);
        out.push(Arc::new(worker::eval::Eval::new(suite.clone(), em.clone())));
        out.push(Arc::new(worker::chain::Chain::new(suite.clone(), em)));
    }
    if caps.contains(&Capability::Train) {
        out.push(Arc::new(Train::new(suite.clone(), TrainMetrics::new(metrics), train_threads)));
    }
    out.push(Arc::new(Dataset::new(suite)));
    Ok(out)
}
