//! Persistence of the scheduler's state behind a small trait, with the sled backend.
//!
//! Every state transition is committed in one transaction and flushed before the
//! coordinator acknowledges it, so a coordinator killed at any moment restarts from its
//! store with every acknowledged transition (a trial here found sled 0.34.7 lost no
//! acknowledged write under kill -9 with transactions plus `flush`, and lost most without
//! the flush).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use protocol::msg::{Lineage, LogEvent};
use protocol::{ArtifactId, TaskId, TaskKey};
use sled::Transactional;

use crate::sm::{Changes, PipelineRec, State, TaskRec};

/// Store format version.
pub const STORE_VERSION: u32 = 1;

/// Errors of a store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The backend failed.
    #[error("store at {}: {message}", path.display())]
    Backend {
        /// The store's folder.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A record that does not decode (another version, or damage).
    #[error("store at {}: record {key} does not decode ({message}); it was written by another gen2act version or damaged", path.display())]
    Corrupt {
        /// The store's folder.
        path: PathBuf,
        /// The record.
        key: String,
        /// The decoder's message.
        message: String,
    },
}

/// Where the scheduler's state lives.
pub trait Store {
    /// The persisted state, `None` for a new store.
    fn load(&self) -> Result<Option<State>, StoreError>;
    /// Writes the records `changes` names, as they are in `state`, and appends its log
    /// events and lineage, atomically; durable only after [`Store::flush`].
    fn write(&mut self, state: &State, changes: &Changes) -> Result<(), StoreError>;
    /// Makes every write so far durable. Calls from many threads may share one disk sync
    /// (group commit): each caller returns once its own writes are on disk.
    fn flush(&self) -> Result<(), StoreError>;
    /// Durably writes `changes`: [`Store::write`] then [`Store::flush`].
    fn commit(&mut self, state: &State, changes: &Changes) -> Result<(), StoreError> {
        self.write(state, changes)?;
        self.flush()
    }
    /// A task's history, oldest first.
    fn events(&self, task: &TaskId) -> Result<Vec<LogEvent>, StoreError>;
    /// Where an artifact came from, if a completion registered it.
    fn lineage(&self, id: &ArtifactId) -> Result<Option<Lineage>, StoreError>;
}

/// The sled store: trees `tasks`, `pipelines`, `cache`, `events`, `lineage` and `meta`,
/// JSON records. Cloning shares the database (sled handles are reference counted).
#[derive(Debug, Clone)]
pub struct SledStore {
    path: PathBuf,
    db: sled::Db,
    tasks: sled::Tree,
    pipelines: sled::Tree,
    cache: sled::Tree,
    events: sled::Tree,
    lineage: sled::Tree,
    meta: sled::Tree,
}

/// Events of a task sort together: the task's key, a newline, then a big-endian sequence.
fn event_prefix(id: &TaskId) -> Vec<u8> {
    let mut k = task_key(id);
    k.push(b'\n');
    k
}

fn task_key(id: &TaskId) -> Vec<u8> {
    enc(id)
}

fn enc<T: serde::Serialize>(v: &T) -> Vec<u8> {
    // The record types serialise infallibly (no maps with non-string keys).
    serde_json::to_vec(v).unwrap_or_default()
}

/// How long [`SledStore::open`] waits for the database's file lock.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// Opens the sled database in `path`, waiting up to [`LOCK_WAIT`] for its file lock. A
/// database dropped in this process lets go of its lock only when sled's background
/// writers have finished with its file, a moment after the drop (a coordinator restarted
/// in process, a test reopening its store); another process that holds the lock still
/// gets sled's error, [`LOCK_WAIT`] later.
fn open_locked(path: &Path) -> sled::Result<sled::Db> {
    let deadline = std::time::Instant::now() + LOCK_WAIT;
    loop {
        match sled::Config::new().path(path).open() {
            Err(sled::Error::Io(e))
                if e.kind() == std::io::ErrorKind::WouldBlock && std::time::Instant::now() < deadline =>
            {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            other => return other,
        }
    }
}

impl SledStore {
    /// Opens (or creates) the store in `path`.
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let err = |e: sled::Error| StoreError::Backend { path: path.to_path_buf(), message: e.to_string() };
        let db = open_locked(path).map_err(err)?;
        let tree = |n: &str| db.open_tree(n).map_err(err);
        let store = SledStore {
            path: path.to_path_buf(),
            tasks: tree("tasks")?,
            pipelines: tree("pipelines")?,
            cache: tree("cache")?,
            events: tree("events")?,
            lineage: tree("lineage")?,
            meta: tree("meta")?,
            db,
        };
        match store.meta.get("version").map_err(err)? {
            None => {
                store.meta.insert("version", serde_json::to_vec(&STORE_VERSION).unwrap_or_default()).map_err(err)?;
                store.db.flush().map_err(err)?;
            }
            Some(v) if v.as_ref() == serde_json::to_vec(&STORE_VERSION).unwrap_or_default().as_slice() => {}
            Some(v) => {
                return Err(StoreError::Corrupt {
                    path: path.to_path_buf(),
                    key: "meta/version".into(),
                    message: format!("version {} is not {STORE_VERSION}", String::from_utf8_lossy(&v)),
                });
            }
        }
        Ok(store)
    }

    /// The key lease secrets derive from ([`crate::auth`]): made on the first call and kept,
    /// so a restarted coordinator still knows the leases it granted.
    pub fn lease_key(&self) -> Result<crate::auth::LeaseKey, StoreError> {
        if let Some(v) = self.meta.get("lease_key").map_err(|e| self.backend(e))? {
            let bytes: [u8; 32] = v.as_ref().try_into().map_err(|_| StoreError::Corrupt {
                path: self.path.clone(),
                key: "meta/lease_key".into(),
                message: format!("{} bytes, not 32", v.len()),
            })?;
            return Ok(crate::auth::LeaseKey::from_bytes(bytes));
        }
        let key = crate::auth::LeaseKey::random().map_err(|e| self.backend(e))?;
        self.meta.insert("lease_key", key.bytes().as_slice()).map_err(|e| self.backend(e))?;
        self.db.flush().map_err(|e| self.backend(e))?;
        Ok(key)
    }

    /// Another tree of the same database, flushed with it (the small artifacts live in one).
    pub fn tree(&self, name: &str) -> Result<sled::Tree, StoreError> {
        self.db.open_tree(name).map_err(|e| self.backend(e))
    }

    /// The database's folder.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn backend(&self, message: impl ToString) -> StoreError {
        StoreError::Backend { path: self.path.clone(), message: message.to_string() }
    }

    fn decode<T: serde::de::DeserializeOwned>(&self, tree: &str, key: &[u8], value: &[u8]) -> Result<T, StoreError> {
        serde_json::from_slice(value).map_err(|e| StoreError::Corrupt {
            path: self.path.clone(),
            key: format!("{tree}/{}", String::from_utf8_lossy(key)),
            message: e.to_string(),
        })
    }
}

impl Store for SledStore {
    fn load(&self) -> Result<Option<State>, StoreError> {
        let Some(rng) = self.meta.get("rng").map_err(|e| self.backend(e))? else { return Ok(None) };
        let mut state = State { rng: self.decode("meta", b"rng", &rng)?, ..State::default() };
        for kv in self.pipelines.iter() {
            let (k, v) = kv.map_err(|e| self.backend(e))?;
            let p: PipelineRec = self.decode("pipelines", &k, &v)?;
            state.pipelines.insert(p.spec.name.clone(), p);
        }
        for kv in self.tasks.iter() {
            let (k, v) = kv.map_err(|e| self.backend(e))?;
            let t: TaskRec = self.decode("tasks", &k, &v)?;
            state.tasks.insert(t.id.clone(), t);
        }
        for kv in self.cache.iter() {
            let (k, v) = kv.map_err(|e| self.backend(e))?;
            let key: TaskKey = self.decode("cache", &k, &k)?;
            state.cache.insert(key, self.decode("cache", &k, &v)?);
        }
        Ok(Some(state))
    }

    fn write(&mut self, state: &State, changes: &Changes) -> Result<(), StoreError> {
        let tasks: Vec<(Vec<u8>, Option<Vec<u8>>)> =
            changes.tasks.iter().map(|id| (task_key(id), state.tasks.get(id).map(enc))).collect();
        let pipelines: Vec<(Vec<u8>, Option<Vec<u8>>)> =
            changes.pipelines.iter().map(|n| (n.as_bytes().to_vec(), state.pipelines.get(n).map(enc))).collect();
        let cache: Vec<(Vec<u8>, Option<Vec<u8>>)> =
            changes.cache.iter().map(|k| (enc(k), state.cache.get(k).map(enc))).collect();
        let mut events = Vec::with_capacity(changes.events.len());
        for (id, e) in &changes.events {
            let mut k = event_prefix(id);
            k.extend_from_slice(&self.db.generate_id().map_err(|e| self.backend(e))?.to_be_bytes());
            events.push((k, Some(enc(e))));
        }
        let lineage: Vec<(Vec<u8>, Option<Vec<u8>>)> =
            changes.lineage.iter().map(|l| (l.id.as_str().as_bytes().to_vec(), Some(enc(l)))).collect();
        let rng = enc(&state.rng);
        (&self.tasks, &self.pipelines, &self.cache, &self.events, &self.lineage, &self.meta)
            .transaction(|(t, p, c, e, l, m)| {
                for (tree, rows) in [(t, &tasks), (p, &pipelines), (c, &cache), (e, &events), (l, &lineage)] {
                    for (k, v) in rows.iter() {
                        match v {
                            Some(v) => tree.insert(k.as_slice(), v.as_slice())?,
                            None => tree.remove(k.as_slice())?,
                        };
                    }
                }
                m.insert("rng", rng.as_slice())?;
                Ok::<(), sled::transaction::ConflictableTransactionError<()>>(())
            })
            .map_err(|e| self.backend(format!("transaction failed: {e:?}")))?;
        Ok(())
    }

    fn flush(&self) -> Result<(), StoreError> {
        self.db.flush().map_err(|e| self.backend(e))?;
        Ok(())
    }

    fn events(&self, task: &TaskId) -> Result<Vec<LogEvent>, StoreError> {
        let mut out = Vec::new();
        for kv in self.events.scan_prefix(event_prefix(task)) {
            let (k, v) = kv.map_err(|e| self.backend(e))?;
            out.push(self.decode("events", &k, &v)?);
        }
        Ok(out)
    }

    fn lineage(&self, id: &ArtifactId) -> Result<Option<Lineage>, StoreError> {
        match self.lineage.get(id.as_str()).map_err(|e| self.backend(e))? {
            Some(v) => Ok(Some(self.decode("lineage", id.as_str().as_bytes(), &v)?)),
            None => Ok(None),
        }
    }
}

/// Store faults made on purpose, for the tests of fail-stop storage and of gc: the
/// `write`-th write or the `flush`-th flush (counted from 1, across clones) fails; the ones
/// after it succeed again, as a disk may report one failed `fsync` and then succeed for data
/// it dropped. `gc_pause_ms` holds artifact gc that long after finding what to remove, and
/// again after its second look at the references, so a test can land a report in each gap.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StoreFaults {
    /// The write that fails.
    pub write: Option<u64>,
    /// The flush that fails.
    pub flush: Option<u64>,
    /// How long gc waits after its plan, and again before its removals, milliseconds.
    pub gc_pause_ms: Option<u64>,
}

impl std::str::FromStr for StoreFaults {
    type Err = String;

    /// `write:N`, `flush:N`, `gc_pause:MS`, comma-separated.
    fn from_str(s: &str) -> Result<Self, String> {
        let mut f = StoreFaults::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let bad = || {
                format!(
                    "store fault `{part}`: write `write:N`, `flush:N` or `gc_pause:MS` (N, MS from 1), comma-separated"
                )
            };
            let (what, n) = part.split_once(':').ok_or_else(bad)?;
            let n: u64 = n.parse().ok().filter(|n| *n >= 1).ok_or_else(bad)?;
            match what {
                "write" => f.write = Some(n),
                "flush" => f.flush = Some(n),
                "gc_pause" => f.gc_pause_ms = Some(n),
                _ => return Err(bad()),
            }
        }
        Ok(f)
    }
}

/// A store whose writes and flushes fail as its [`StoreFaults`] say; otherwise the store it wraps.
#[derive(Debug, Clone)]
pub struct FaultyStore<S> {
    inner: S,
    faults: StoreFaults,
    writes: Arc<AtomicU64>,
    flushes: Arc<AtomicU64>,
}

impl<S: Store> FaultyStore<S> {
    /// `inner`, failing as `faults` says.
    pub fn new(inner: S, faults: StoreFaults) -> Self {
        FaultyStore { inner, faults, writes: Arc::default(), flushes: Arc::default() }
    }

    fn injected(what: &str, n: u64) -> StoreError {
        StoreError::Backend { path: PathBuf::from("(faulty store)"), message: format!("{what} {n} failed on purpose") }
    }
}

impl<S: Store> Store for FaultyStore<S> {
    fn load(&self) -> Result<Option<State>, StoreError> {
        self.inner.load()
    }

    fn write(&mut self, state: &State, changes: &Changes) -> Result<(), StoreError> {
        let n = self.writes.fetch_add(1, Ordering::SeqCst) + 1;
        if self.faults.write == Some(n) {
            return Err(Self::injected("write", n));
        }
        self.inner.write(state, changes)
    }

    fn flush(&self) -> Result<(), StoreError> {
        let n = self.flushes.fetch_add(1, Ordering::SeqCst) + 1;
        if self.faults.flush == Some(n) {
            return Err(Self::injected("flush", n));
        }
        self.inner.flush()
    }

    fn events(&self, task: &TaskId) -> Result<Vec<LogEvent>, StoreError> {
        self.inner.events(task)
    }

    fn lineage(&self, id: &ArtifactId) -> Result<Option<Lineage>, StoreError> {
        self.inner.lineage(id)
    }
}

#[cfg(test)]
mod tests {
    use super::StoreFaults;

    #[test]
    fn store_faults_parse_and_refuse_by_name() {
        assert_eq!("write:3".parse::<StoreFaults>(), Ok(StoreFaults { write: Some(3), ..Default::default() }));
        assert_eq!(
            "flush:1, write:9,gc_pause:500".parse(),
            Ok(StoreFaults { write: Some(9), flush: Some(1), gc_pause_ms: Some(500) })
        );
        for bad in ["write", "write:0", "fsync:2", "flush:x"] {
            let e = bad.parse::<StoreFaults>().expect_err(bad);
            assert!(e.contains(bad) && e.contains("write:N"), "{e}");
        }
    }
}
