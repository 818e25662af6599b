//! The content-addressed artifact store beside the database: `blobs/<2 hex>/<64 hex>`.
//!
//! Bytes are streamed into `tmp/`, hashed on the way, synced, checked against the expected
//! id when one is given, and renamed into place: a blob under its final name is always
//! whole and always has the hash it is named after. Leftover temporary files of a crash are
//! removed on open.

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use protocol::ArtifactId;

use crate::sm::{State, TaskState};

/// Errors of the blob store.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// A file operation failed.
    #[error("{what} failed for {}: {source}", path.display())]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Bytes whose hash is not the one announced; nothing was stored.
    #[error(
        "artifact bytes hash to {got}, not the announced {expected}; the transfer was corrupted and nothing was stored"
    )]
    HashMismatch {
        /// What was announced.
        expected: ArtifactId,
        /// What arrived.
        got: ArtifactId,
    },
    /// No such artifact.
    #[error("no artifact {0} in the store; `g2a artifacts ls` lists what there is")]
    Missing(ArtifactId),
}

/// What garbage collection did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GcReport {
    /// Blobs removed.
    pub removed: usize,
    /// Bytes freed.
    pub bytes_freed: u64,
    /// Blobs kept.
    pub kept: usize,
}

/// The blob store.
#[derive(Debug, Clone)]
pub struct BlobStore {
    root: PathBuf,
}

fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> BlobError {
    let path = path.to_path_buf();
    move |source| BlobError::Io { what, path, source }
}

impl BlobStore {
    /// Opens (or creates) the store under `root`, clearing leftovers of interrupted writes.
    pub fn open(root: &Path) -> Result<Self, BlobError> {
        for sub in ["blobs", "tmp"] {
            let d = root.join(sub);
            std::fs::create_dir_all(&d).map_err(io("creating the blob folder", &d))?;
        }
        let tmp = root.join("tmp");
        for e in std::fs::read_dir(&tmp).map_err(io("listing", &tmp))? {
            let p = e.map_err(io("listing", &tmp))?.path();
            std::fs::remove_file(&p).map_err(io("removing a partial blob", &p))?;
        }
        Ok(BlobStore { root: root.to_path_buf() })
    }

    /// Where the blob `id` lives (whether or not it exists).
    pub fn path_of(&self, id: &ArtifactId) -> PathBuf {
        let s = id.as_str();
        self.root.join("blobs").join(&s[..2]).join(s)
    }

    /// Whether the store holds `id`.
    pub fn contains(&self, id: &ArtifactId) -> bool {
        self.path_of(id).is_file()
    }

    /// Stores bytes; returns their id (storing the same bytes twice is a no-op).
    pub fn put(&self, bytes: &[u8]) -> Result<ArtifactId, BlobError> {
        self.put_reader(bytes, None).map(|(id, _)| id)
    }

    /// Streams bytes into the store, refusing them when `expected` is given and differs.
    pub fn put_reader(
        &self,
        mut reader: impl Read,
        expected: Option<&ArtifactId>,
    ) -> Result<(ArtifactId, u64), BlobError> {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = self.root.join("tmp").join(format!("{}-{n}", std::process::id()));
        let mut file = std::fs::File::create(&tmp).map_err(io("creating", &tmp))?;
        let mut hasher = blake3::Hasher::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut size = 0u64;
        let copied = (|| -> Result<(), BlobError> {
            loop {
                let k = reader.read(&mut buf).map_err(io("reading the artifact stream for", &tmp))?;
                if k == 0 {
                    return Ok(());
                }
                hasher.update(&buf[..k]);
                file.write_all(&buf[..k]).map_err(io("writing", &tmp))?;
                size += k as u64;
            }
        })();
        let finished = copied.and_then(|()| file.sync_all().map_err(io("syncing", &tmp)));
        drop(file);
        let id = ArtifactId::try_from(hasher.finalize().to_hex().to_string()).map_err(|e| BlobError::Io {
            what: "hashing",
            path: tmp.clone(),
            source: std::io::Error::other(e),
        });
        let outcome = finished.and(id).and_then(|id| match expected {
            Some(e) if *e != id => Err(BlobError::HashMismatch { expected: e.clone(), got: id }),
            _ => Ok(id),
        });
        let id = match outcome {
            Ok(id) => id,
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                return Err(e);
            }
        };
        let dest = self.path_of(&id);
        if let Some(dir) = dest.parent() {
            std::fs::create_dir_all(dir).map_err(io("creating", dir))?;
        }
        std::fs::rename(&tmp, &dest).map_err(io("renaming into place", &dest))?;
        Ok((id, size))
    }

    /// Reads a blob, checking its hash.
    pub fn get(&self, id: &ArtifactId) -> Result<Vec<u8>, BlobError> {
        let p = self.path_of(id);
        if !p.is_file() {
            return Err(BlobError::Missing(id.clone()));
        }
        let bytes = std::fs::read(&p).map_err(io("reading", &p))?;
        let got = ArtifactId::of(&bytes);
        if got != *id {
            return Err(BlobError::HashMismatch { expected: id.clone(), got });
        }
        Ok(bytes)
    }

    /// Every blob with its size, sorted by id.
    pub fn list(&self) -> Result<Vec<(ArtifactId, u64)>, BlobError> {
        let mut out = Vec::new();
        let blobs = self.root.join("blobs");
        for dir in std::fs::read_dir(&blobs).map_err(io("listing", &blobs))? {
            let dir = dir.map_err(io("listing", &blobs))?.path();
            for e in std::fs::read_dir(&dir).map_err(io("listing", &dir))? {
                let e = e.map_err(io("listing", &dir))?;
                let name = e.file_name().to_string_lossy().into_owned();
                if let Ok(id) = ArtifactId::try_from(name) {
                    let size = e.metadata().map_err(io("reading metadata of", &e.path()))?.len();
                    out.push((id, size));
                }
            }
        }
        out.sort();
        Ok(out)
    }

    /// Removes every blob not in `keep`.
    pub fn gc(&self, keep: &BTreeSet<ArtifactId>) -> Result<GcReport, BlobError> {
        let mut report = GcReport::default();
        for (id, size) in self.list()? {
            if keep.contains(&id) {
                report.kept += 1;
            } else {
                let p = self.path_of(&id);
                std::fs::remove_file(&p).map_err(io("removing", &p))?;
                report.removed += 1;
                report.bytes_freed += size;
            }
        }
        Ok(report)
    }
}

/// Every artifact the scheduler's state still refers to: task inputs and outputs, cache.
pub fn referenced(state: &State) -> BTreeSet<ArtifactId> {
    let mut out: BTreeSet<ArtifactId> = state.cache.values().flatten().cloned().collect();
    for t in state.tasks.values() {
        out.extend(t.inputs.iter().cloned());
        if let TaskState::Completed { outputs, .. } = &t.state {
            out.extend(outputs.iter().cloned());
        }
    }
    out
}
