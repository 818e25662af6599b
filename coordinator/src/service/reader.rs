//! The read-only calls answered from a store folder no coordinator serves.

use protocol::msg::{ArtifactView, Control, ControlReply};

use super::{Core, ServiceError, open_store, restored};
use crate::blobs::Artifacts;
use crate::store::Store;

/// A store folder that no coordinator is serving, answering the calls that change nothing
/// (status, logs, lineage, the artifact list) as its coordinator would, from the state it
/// left: what `g2a report --store` and `g2a artifacts ... --store` read a stopped cluster
/// with. The scheduler's state is never written back; opening does what opening a store
/// always does (the version record of a new database, clearing `blobs/tmp` of uploads that
/// no coordinator can still be making, since the reader holds the database's lock).
pub struct StoreReader {
    core: Core,
    blobs: Artifacts,
}

impl StoreReader {
    /// Opens `dir` (see [`open_store`]; refused while a coordinator holds it) and restores
    /// the scheduler's state from it.
    pub fn open(dir: &std::path::Path) -> Result<Self, ServiceError> {
        let (store, blobs) = open_store(dir)?;
        let sched = restored(&store, crate::Config::default())?;
        Ok(StoreReader { core: Core { sched, store: Box::new(store) }, blobs })
    }

    /// The store's artifacts.
    pub fn artifacts(&self) -> &Artifacts {
        &self.blobs
    }

    /// The answer to a call that reads; a call that would change the cluster (or asks about
    /// live workers) is refused, naming the running coordinator it needs.
    pub fn call(&self, call: &Control) -> ControlReply {
        match call {
            Control::Status { pipeline, counts_only } => {
                ControlReply::Status(self.core.status(pipeline.as_deref(), *counts_only))
            }
            Control::Logs { task } => self.core.logs(task),
            Control::Lineage { id } => self.core.lineage(id),
            Control::Artifacts => artifact_views(&self.blobs, &*self.core.store)
                .map_or_else(|e| ControlReply::Refused(e.to_string()), ControlReply::Artifacts),
            // Not the call itself in the message: some carry the cluster token.
            _ => ControlReply::Refused(
                "this call needs a running coordinator; a store folder answers status, logs, lineage and the artifact list"
                    .into(),
            ),
        }
    }
}

/// Every stored artifact, sorted by id, with its size and the task that made it (none for
/// uploads by hand): `g2a artifacts ls`, from the cluster or from a store folder.
pub fn artifact_views(blobs: &Artifacts, store: &dyn Store) -> Result<Vec<ArtifactView>, crate::blobs::BlobError> {
    Ok(blobs
        .list()?
        .into_iter()
        .map(|(id, size_bytes)| {
            let producer = store.lineage(&id).ok().flatten().map(|l| l.task);
            ArtifactView { id, size_bytes, producer }
        })
        .collect())
}
