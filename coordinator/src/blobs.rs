//! The coordinator's artifact store: the content-addressed [`blobstore`] folder beside the
//! database, and what in the scheduler's state keeps a blob alive.

use std::collections::BTreeSet;

pub use blobstore::{BlobError, BlobStore, ChunkProgress, GcReport};
use protocol::ArtifactId;

use crate::sm::{State, TaskState};

/// Every artifact the scheduler's state still refers to: task inputs and outputs, cache.
pub fn referenced(state: &State) -> BTreeSet<ArtifactId> {
    let mut out: BTreeSet<ArtifactId> = state.cache.values().flatten().cloned().collect();
    for t in state.tasks.values() {
        out.extend(t.inputs.iter().cloned());
        out.extend(t.checkpoint.iter().cloned());
        if let TaskState::Completed { outputs, .. } = &t.state {
            out.extend(outputs.iter().cloned());
        }
    }
    out
}
