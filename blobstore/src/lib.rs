//! A content-addressed folder of files, `blobs/<2 hex>/<64 hex>`: the coordinator's
//! artifact store and every worker's download cache.
//!
//! Bytes are streamed (or assembled chunk by chunk) into `tmp/`, hashed, synced, checked
//! against the expected id, and renamed into place: a blob under its final name is always
//! whole and always has the hash it is named after. Leftover temporary files of a crash are
//! removed on open. This crate knows nothing of the network or the scheduler.

use std::collections::BTreeSet;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use protocol::ArtifactId;

/// Errors of the blob store.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// A file operation failed.
    // The io error is in the message and not a `source` (which error chains print again).
    #[error("{what} failed for {}: {cause}", path.display())]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: std::io::Error,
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
    /// A chunk that does not fit the announced size.
    #[error("chunk of artifact {id} at byte {offset} with {len} bytes runs past its announced size of {total} bytes")]
    ChunkPastEnd {
        /// The artifact.
        id: ArtifactId,
        /// The chunk's first byte.
        offset: u64,
        /// The chunk's length.
        len: u64,
        /// The announced size.
        total: u64,
    },
}

/// Where a chunked upload stands after a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkProgress {
    /// Send the chunk that starts at this byte next.
    Need(u64),
    /// The artifact is whole, checked and stored.
    Stored,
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
    move |cause| BlobError::Io { what, path, cause }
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

    /// A fresh name in `tmp/`.
    fn tmp_path(&self) -> PathBuf {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.root.join("tmp").join(format!("{}-{n}", std::process::id()))
    }

    /// Streams bytes into the store, refusing them when `expected` is given and differs.
    pub fn put_reader(
        &self,
        mut reader: impl Read,
        expected: Option<&ArtifactId>,
    ) -> Result<(ArtifactId, u64), BlobError> {
        let tmp = self.tmp_path();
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
        let id = ArtifactId::from_hash(hasher.finalize());
        let outcome = finished.map(|()| id).and_then(|id| match expected {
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
        self.install(&tmp, &id)?;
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

    /// What garbage collection may remove: every blob not in `keep` that is older than
    /// `min_age` (a blob just uploaded by a task that has not reported yet is referenced by
    /// nothing for a moment), with its size, and how many it keeps.
    pub fn collectable(
        &self,
        keep: &BTreeSet<ArtifactId>,
        min_age: Duration,
    ) -> Result<(Vec<(ArtifactId, u64)>, usize), BlobError> {
        let now = SystemTime::now();
        let (mut out, mut kept) = (Vec::new(), 0);
        for (id, size) in self.list()? {
            let young = std::fs::metadata(self.path_of(&id))
                .and_then(|m| m.modified())
                .map(|t| now.duration_since(t).unwrap_or_default() < min_age)
                .unwrap_or(false);
            if keep.contains(&id) || young {
                kept += 1;
            } else {
                out.push((id, size));
            }
        }
        Ok((out, kept))
    }

    /// Removes blob `id`; one already gone is no error.
    pub fn remove(&self, id: &ArtifactId) -> Result<(), BlobError> {
        let p = self.path_of(id);
        match std::fs::remove_file(&p) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(BlobError::Io { what: "removing", path: p, cause: e })
            }
            _ => Ok(()),
        }
    }

    /// One chunk of a blob: `len` bytes from `offset` (fewer at the end) and the blob's size.
    /// The reader checks the whole against the id; chunks are not hashed one by one.
    pub fn read_chunk(&self, id: &ArtifactId, offset: u64, len: u64) -> Result<(u64, Vec<u8>), BlobError> {
        let p = self.path_of(id);
        let mut f = std::fs::File::open(&p).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => BlobError::Missing(id.clone()),
            _ => BlobError::Io { what: "opening", path: p.clone(), cause: e },
        })?;
        let total = f.metadata().map_err(io("reading metadata of", &p))?.len();
        let start = offset.min(total);
        let n = len.min(total - start);
        f.seek(SeekFrom::Start(start)).map_err(io("seeking in", &p))?;
        let mut buf = vec![0u8; n as usize];
        f.read_exact(&mut buf).map_err(io("reading", &p))?;
        Ok((total, buf))
    }

    /// Adds one chunk to the upload `upload` of blob `id` (`total` bytes in all). Chunks
    /// arrive in order; a repeated or early chunk is answered with the offset the upload
    /// needs next, so a sender can resume. When the last byte arrives the whole is hashed,
    /// checked against `id`, synced and renamed into place; a mismatch stores nothing.
    pub fn put_chunk(
        &self,
        upload: &str,
        id: &ArtifactId,
        offset: u64,
        total: u64,
        bytes: &[u8],
    ) -> Result<ChunkProgress, BlobError> {
        use std::os::unix::fs::FileExt;
        let tmp = self.partial_path(upload, id);
        if self.contains(id) {
            let _ = std::fs::remove_file(&tmp);
            // Re-uploading counts as new: gc's minimum age protects it until its report lands.
            if let Ok(f) = std::fs::File::options().write(true).open(self.path_of(id)) {
                let _ = f.set_modified(SystemTime::now());
            }
            return Ok(ChunkProgress::Stored);
        }
        let len = bytes.len() as u64;
        if offset.saturating_add(len) > total {
            return Err(BlobError::ChunkPastEnd { id: id.clone(), offset, len, total });
        }
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .read(true)
            .open(&tmp)
            .map_err(io("opening the partial upload", &tmp))?;
        let have = f.metadata().map_err(io("reading metadata of", &tmp))?.len();
        if offset > have {
            return Ok(ChunkProgress::Need(have));
        }
        // Written at its offset, not appended: a chunk sent twice at the same moment (a retry
        // racing the original) writes the same bytes to the same place.
        f.write_all_at(bytes, offset).map_err(io("writing", &tmp))?;
        let have = have.max(offset + len);
        if have < total {
            return Ok(ChunkProgress::Need(have));
        }
        f.seek(SeekFrom::Start(0)).map_err(io("seeking in", &tmp))?;
        let mut hasher = blake3::Hasher::new();
        hasher.update_reader(&mut f).map_err(io("hashing", &tmp))?;
        let got = ArtifactId::from_hash(hasher.finalize());
        if got != *id {
            drop(f);
            let _ = std::fs::remove_file(&tmp);
            return Err(BlobError::HashMismatch { expected: id.clone(), got });
        }
        f.sync_all().map_err(io("syncing", &tmp))?;
        drop(f);
        match self.install(&tmp, id) {
            Ok(()) => Ok(ChunkProgress::Stored),
            // The racing twin of this call installed it first.
            Err(_) if self.contains(id) => Ok(ChunkProgress::Stored),
            Err(e) => Err(e),
        }
    }

    /// Bytes that partial uploads hold in `tmp/` now.
    pub fn partial_bytes(&self) -> u64 {
        let tmp = self.root.join("tmp");
        let Ok(entries) = std::fs::read_dir(&tmp) else { return 0 };
        entries.filter_map(|e| e.ok()?.metadata().ok()).map(|m| m.len()).sum()
    }

    /// Removes partial uploads untouched for `older_than` (their senders gave up, or died);
    /// returns how many, and their bytes. A sender that comes back starts over.
    pub fn sweep_partials(&self, older_than: Duration) -> Result<(usize, u64), BlobError> {
        let tmp = self.root.join("tmp");
        let mut swept = (0, 0);
        for e in std::fs::read_dir(&tmp).map_err(io("listing", &tmp))? {
            let path = e.map_err(io("listing", &tmp))?.path();
            let Ok(meta) = std::fs::metadata(&path) else { continue };
            let idle = meta.modified().ok().and_then(|m| m.elapsed().ok()).unwrap_or_default();
            if path.extension().is_some_and(|x| x == "part") && idle >= older_than {
                std::fs::remove_file(&path).map_err(io("removing an expired partial upload", &path))?;
                swept = (swept.0 + 1, swept.1 + meta.len());
            }
        }
        Ok(swept)
    }

    fn partial_path(&self, upload: &str, id: &ArtifactId) -> PathBuf {
        let tag: String = upload.chars().filter(|c| protocol::ids::is_name_char(*c)).collect();
        self.root.join("tmp").join(format!("{id}-{tag}.part"))
    }

    /// Removes what an abandoned upload `upload` of `id` left.
    pub fn discard_partial(&self, upload: &str, id: &ArtifactId) {
        let _ = std::fs::remove_file(self.partial_path(upload, id));
    }

    /// Renames a synced temporary file into place and syncs the folders, so that the name
    /// survives a power loss before anything durable refers to it.
    fn install(&self, tmp: &Path, id: &ArtifactId) -> Result<(), BlobError> {
        let dest = self.path_of(id);
        let dir = dest.parent().map(Path::to_path_buf).unwrap_or_else(|| self.root.join("blobs"));
        let fresh = !dir.is_dir();
        std::fs::create_dir_all(&dir).map_err(io("creating", &dir))?;
        std::fs::rename(tmp, &dest).map_err(io("renaming into place", &dest))?;
        let sync_dir =
            |d: &Path| std::fs::File::open(d).and_then(|f| f.sync_all()).map_err(io("syncing the folder", d));
        sync_dir(&dir)?;
        if fresh {
            sync_dir(&self.root.join("blobs"))?;
        }
        Ok(())
    }
}
