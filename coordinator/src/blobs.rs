//! The coordinator's artifact store: the content-addressed [`blobstore`] folder beside the
//! database for uploaded artifacts, a sled tree for the small outputs that ride in reports,
//! and what in the scheduler's state keeps an artifact alive.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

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

/// The sled tree of small artifacts.
pub const SMALL_TREE: &str = "small_artifacts";

/// Artifacts: uploaded ones are files of a [`BlobStore`]; outputs small enough to ride in
/// their report live in a sled tree of the scheduler's database, written before the report
/// is judged and made durable by the same group commit as the report that names them, so
/// they cost no file and no disk sync of their own. Readers see one store.
///
/// A small artifact's value is the time it was stored (milliseconds since the epoch, 8
/// bytes big-endian, for garbage collection's minimum age) then its bytes.
#[derive(Debug, Clone)]
pub struct Artifacts {
    files: BlobStore,
    small: sled::Tree,
    db_path: PathBuf,
}

/// A small artifact's value: the time it was stored, and its bytes.
fn split_value(v: &[u8]) -> (u64, &[u8]) {
    match v.split_first_chunk::<8>() {
        Some((at, bytes)) => (u64::from_be_bytes(*at), bytes),
        None => (0, &[]),
    }
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

impl Artifacts {
    /// Both parts: `small` is a tree of the database at `db_path` (named in errors).
    pub fn new(files: BlobStore, small: sled::Tree, db_path: PathBuf) -> Self {
        Artifacts { files, small, db_path }
    }

    /// The uploaded artifacts' files.
    pub fn files(&self) -> &BlobStore {
        &self.files
    }

    fn db_error(&self, what: &'static str, e: sled::Error) -> BlobError {
        BlobError::Io { what, path: self.db_path.clone(), cause: std::io::Error::other(e.to_string()) }
    }

    fn small_bytes(&self, id: &ArtifactId) -> Result<Option<sled::IVec>, BlobError> {
        self.small.get(id.as_str()).map_err(|e| self.db_error("reading a small artifact", e))
    }

    /// Whether `id` is stored (durable once the write that follows it is).
    pub fn contains(&self, id: &ArtifactId) -> bool {
        self.small.contains_key(id.as_str()).unwrap_or(false) || self.files.contains(id)
    }

    /// Stores a small artifact whose bytes must hash to `expected`. Durable with the next
    /// flush of the database: the caller's commit, which must follow before it is
    /// acknowledged.
    pub fn put_small(&self, bytes: &[u8], expected: &ArtifactId) -> Result<(), BlobError> {
        let got = ArtifactId::of(bytes);
        if got != *expected {
            return Err(BlobError::HashMismatch { expected: expected.clone(), got });
        }
        if self.files.contains(expected) {
            return Ok(());
        }
        // Stored again (by a report sent again, or a rerun that made the same bytes), it gets
        // a fresh time: gc keeps what was stored this recently, and its report is on its way.
        let mut value = Vec::with_capacity(8 + bytes.len());
        value.extend_from_slice(&now_ms().to_be_bytes());
        value.extend_from_slice(bytes);
        self.small.insert(expected.as_str(), value).map_err(|e| self.db_error("storing a small artifact", e))?;
        Ok(())
    }

    /// Takes one chunk of an upload (see [`BlobStore::put_chunk`]); an artifact already
    /// stored, in either part, is answered as stored.
    pub fn put_chunk(
        &self,
        upload: &str,
        id: &ArtifactId,
        offset: u64,
        total: u64,
        bytes: &[u8],
    ) -> Result<ChunkProgress, BlobError> {
        if self.small.contains_key(id.as_str()).unwrap_or(false) {
            return Ok(ChunkProgress::Stored);
        }
        self.files.put_chunk(upload, id, offset, total, bytes)
    }

    /// One chunk of an artifact and its size (see [`BlobStore::read_chunk`]).
    pub fn read_chunk(&self, id: &ArtifactId, offset: u64, len: u64) -> Result<(u64, Vec<u8>), BlobError> {
        match self.small_bytes(id)? {
            Some(v) => {
                let (_, bytes) = split_value(&v);
                let start = (offset as usize).min(bytes.len());
                let end = start.saturating_add(len as usize).min(bytes.len());
                Ok((bytes.len() as u64, bytes[start..end].to_vec()))
            }
            None => self.files.read_chunk(id, offset, len),
        }
    }

    /// An artifact's size in bytes, `None` when it is not stored.
    pub fn size(&self, id: &ArtifactId) -> Result<Option<u64>, BlobError> {
        if let Some(v) = self.small_bytes(id)? {
            return Ok(Some(split_value(&v).1.len() as u64));
        }
        Ok(std::fs::metadata(self.files.path_of(id)).ok().filter(|m| m.is_file()).map(|m| m.len()))
    }

    /// An artifact's bytes, checked against its id.
    pub fn get(&self, id: &ArtifactId) -> Result<Vec<u8>, BlobError> {
        match self.small_bytes(id)? {
            Some(v) => {
                let (_, bytes) = split_value(&v);
                let got = ArtifactId::of(bytes);
                if got != *id {
                    return Err(BlobError::HashMismatch { expected: id.clone(), got });
                }
                Ok(bytes.to_vec())
            }
            None => self.files.get(id),
        }
    }

    /// Every artifact with its size, sorted by id.
    pub fn list(&self) -> Result<Vec<(ArtifactId, u64)>, BlobError> {
        let mut out = self.files.list()?;
        for kv in self.small.iter() {
            let (k, v) = kv.map_err(|e| self.db_error("listing small artifacts", e))?;
            if let Ok(id) = ArtifactId::try_from(String::from_utf8_lossy(&k).into_owned()) {
                out.push((id, split_value(&v).1.len() as u64));
            }
        }
        out.sort();
        Ok(out)
    }

    /// Removes every artifact not in `keep` and older than `min_age`, in both parts.
    pub fn gc(&self, keep: &BTreeSet<ArtifactId>, min_age: Duration) -> Result<GcReport, BlobError> {
        let plan = self.collectable(keep, min_age)?;
        self.remove_unless(plan, keep)
    }

    /// What [`Artifacts::gc`] would remove: every artifact not in `keep` and older than
    /// `min_age`, in both parts. Nothing is removed yet.
    pub fn collectable(&self, keep: &BTreeSet<ArtifactId>, min_age: Duration) -> Result<GcPlan, BlobError> {
        let (mut remove, mut kept) = self.files.collectable(keep, min_age)?;
        let oldest_kept = now_ms().saturating_sub(min_age.as_millis() as u64);
        for kv in self.small.iter() {
            let (k, v) = kv.map_err(|e| self.db_error("listing small artifacts", e))?;
            let (at, bytes) = split_value(&v);
            let Ok(id) = ArtifactId::try_from(String::from_utf8_lossy(&k).into_owned()) else { continue };
            if keep.contains(&id) || at > oldest_kept {
                kept += 1;
            } else {
                remove.push((id, bytes.len() as u64));
            }
        }
        Ok(GcPlan { remove, kept })
    }

    /// Removes what `plan` holds except what is in `keep` (the references as they are now:
    /// what became referenced since the plan was made stays).
    pub fn remove_unless(&self, plan: GcPlan, keep: &BTreeSet<ArtifactId>) -> Result<GcReport, BlobError> {
        let mut report = GcReport { kept: plan.kept, ..GcReport::default() };
        for (id, size) in plan.remove {
            if keep.contains(&id) {
                report.kept += 1;
                continue;
            }
            // In whichever part holds it (both, for bytes uploaded once and inline once).
            self.small.remove(id.as_str()).map_err(|e| self.db_error("removing a small artifact", e))?;
            self.files.remove(&id)?;
            report.removed += 1;
            report.bytes_freed += size;
        }
        self.small.flush().map_err(|e| self.db_error("flushing", e))?;
        Ok(report)
    }
}

/// What garbage collection may remove, found by [`Artifacts::collectable`].
#[derive(Debug, Default)]
pub struct GcPlan {
    /// The artifacts, with their sizes.
    remove: Vec<(ArtifactId, u64)>,
    /// How many it keeps.
    kept: usize,
}
