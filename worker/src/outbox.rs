//! Finished attempts waiting for the coordinator. An attempt's outcome, log and outputs go
//! to disk (`outbox/` in the worker's data folder) before its report is first sent, and stay
//! until the coordinator answers the report: a coordinator down for any length of time, or a
//! worker restarted meanwhile, loses no finished work. An entry is held by its slot, then by
//! the courier, which sends its report first (with others, and the next lease request riding
//! on them); what no coordinator answered then is sent by the outbox's thread, again and
//! again, until one does.
//!
//! The entries live in one append-only log, `outbox.log`: each entry is a record (the report
//! without its outputs' bytes as a JSON line, then the small outputs' bytes one after the
//! other), written with one `write` and checked by its hash, and answered entries are
//! forgotten by a short record of their name. A worker killed mid-write leaves a torn last
//! record, which the next start cuts off, so an entry is whole or absent; the log is written
//! anew, with only what waits, once it grows past [`COMPACT_BYTES`]. Outputs too large to ride
//! in the report wait beside it in `attempt-*.files/` until they are uploaded (a `.files`
//! folder without its entry is left over from a worker killed while writing, and goes at the
//! next start). The log is synced to disk once a report goes unanswered (it will wait), so
//! an entry that waits survives the host's crash as well as the worker's. The happy path pays
//! no `fsync` and makes or removes no file (one file an attempt, made, renamed and removed,
//! was a sixth of the host's time in the scheduler benchmark: docs/benchmarks.md). A report
//! sent twice (a reply lost, the courier and the thread both sending, or an answered entry
//! whose forgetting a crash undid) is answered as the first was: the coordinator applies it
//! once.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::Ordering;
use std::time::Duration;

use protocol::msg::{self, Ack, FailureKind, InlineOutput, Lease, Outcome, Report, ReportCall, ReportItem, keys};
use protocol::{ArtifactId, LeaseSecret, TaskId};
use serde::{Deserialize, Serialize};

use crate::transfer::{UploadError, try_upload};
use crate::{Ctx, ExecError, Output, call};

/// How often the outbox's thread sends what waits.
const RESEND_EVERY: Duration = Duration::from_millis(500);

/// The log is written anew, with only the entries that wait, once it is this long.
const COMPACT_BYTES: u64 = 4 << 20;

/// The log's file name in the outbox folder.
const LOG: &str = "outbox.log";

/// The finished attempts on disk, and which of them a sender holds now.
pub(crate) struct Outbox {
    dir: PathBuf,
    log: Mutex<Log>,
    sending: Mutex<BTreeSet<String>>,
    /// The entries that may have a `.files` folder: so an attempt whose outputs all ride in
    /// its report costs no look for one.
    with_files: Mutex<BTreeSet<String>>,
}

/// What a report needs besides its outputs' bytes.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Entry {
    task: TaskId,
    attempt: u32,
    secret: LeaseSecret,
    /// Its outputs in order, `None` for a failed attempt.
    outputs: Option<Vec<Placed>>,
    /// A failed attempt's kind and error.
    failure: Option<(FailureKind, String)>,
    log: Vec<String>,
}

/// Where an output waits.
#[derive(Debug, Clone, Serialize, Deserialize)]
enum Placed {
    /// In the entry file after its JSON line, at its place in the order.
    Inline { id: ArtifactId, len: u64 },
    /// A file of the entry's `.files` folder, to upload.
    File { name: String },
    /// Uploaded (its file removed from the entry).
    Uploaded { id: ArtifactId },
}

/// What sending an entry came to.
enum Sent {
    /// The coordinator answered the report.
    Answered,
    /// No coordinator answered: the entry waits.
    Waiting,
}

/// An entry read into memory: what a sender sends.
pub(crate) struct Waiting {
    name: String,
    entry: Entry,
    inline: Vec<u8>,
}

impl Waiting {
    /// The entry's name.
    pub(crate) fn name(&self) -> &str {
        &self.name
    }

    /// Whether outputs wait to be uploaded.
    pub(crate) fn uploads(&self) -> bool {
        self.entry.outputs.iter().flatten().any(|p| matches!(p, Placed::File { .. }))
    }
}

impl Outbox {
    /// The outbox in `dir`: its log read back (a torn last record, from a worker killed while
    /// writing it, cut off), entries of the one-file-an-entry layout of before moved into
    /// it, and `.files` folders without an entry removed.
    pub(crate) fn open(dir: PathBuf) -> std::io::Result<Self> {
        std::fs::create_dir_all(&dir)?;
        let mut log = Log::open(&dir)?;
        for e in std::fs::read_dir(&dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("tmp-") {
                std::fs::remove_file(e.path())?;
            } else if let Some(stem) = name.strip_suffix(".entry") {
                // The layout before the log: one whole file an entry.
                log.put(stem, std::fs::read(e.path())?)?;
                log.file.sync_data()?;
                std::fs::remove_file(e.path())?;
            }
        }
        let mut with_files = BTreeSet::new();
        for e in std::fs::read_dir(&dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(stem) = name.strip_suffix(".files") {
                if log.live.contains_key(stem) {
                    with_files.insert(stem.to_string());
                } else {
                    std::fs::remove_dir_all(e.path())?;
                }
            }
        }
        Ok(Outbox {
            dir,
            log: Mutex::new(log),
            sending: Mutex::new(BTreeSet::new()),
            with_files: Mutex::new(with_files),
        })
    }

    fn log(&self) -> std::sync::MutexGuard<'_, Log> {
        self.log.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Entry `name` may have a `.files` folder from now on.
    fn note_files(&self, name: &str) {
        self.with_files.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(name.to_string());
    }

    /// Removes entry `name`'s `.files` folder, where it may have one.
    fn remove_files(&self, name: &str) {
        if self.with_files.lock().unwrap_or_else(std::sync::PoisonError::into_inner).remove(name) {
            let _ = std::fs::remove_dir_all(self.files_dir(name));
        }
    }

    /// How many finished attempts wait.
    pub(crate) fn len(&self) -> usize {
        self.names().len()
    }

    fn names(&self) -> Vec<String> {
        self.log().live.keys().cloned().collect()
    }

    fn files_dir(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.files"))
    }

    /// Writes an attempt's outcome to disk: outputs small enough ride in the report, the
    /// others are moved (or copied, when they are not the attempt's own files under
    /// `workdir`) beside the entry.
    pub(crate) fn put(
        &self,
        lease: &Lease,
        outcome: Result<Vec<Output>, ExecError>,
        log: Vec<String>,
        workdir: &Path,
    ) -> Result<Waiting, ExecError> {
        let name = format!("attempt-{}-{}", blake3::hash(lease.task.to_string().as_bytes()).to_hex(), lease.attempt);
        let files = self.files_dir(&name);
        // A stale entry of the same attempt (a worker restarted mid-send) is replaced.
        self.remove_files(&name);
        let mut inline = Vec::new();
        let (outputs, failure) = match outcome {
            Ok(outs) => {
                let mut placed = Vec::new();
                for (i, out) in outs.into_iter().enumerate() {
                    match place(&files, i, out, workdir, &mut inline) {
                        Ok(p) => placed.push(p),
                        Err(e) => {
                            // Its folder may have been made before the failure.
                            self.note_files(&name);
                            return Err(e);
                        }
                    }
                }
                if placed.iter().any(|p| matches!(p, Placed::File { .. })) {
                    self.note_files(&name);
                }
                (Some(placed), None)
            }
            Err(e) => (None, Some((e.kind(), e.to_string()))),
        };
        let entry = Entry {
            task: lease.task.clone(),
            attempt: lease.attempt,
            secret: lease.secret.clone(),
            outputs,
            failure,
            log,
        };
        let waiting = Waiting { name, entry, inline };
        // Held by its slot from the start: the outbox's thread leaves it alone until the
        // slot (or the courier after it) lets go of it.
        if let Ok(mut s) = self.sending.lock() {
            s.insert(waiting.name.clone());
        }
        if let Err(e) = self.write(&waiting) {
            self.release(&waiting.name);
            self.remove_files(&waiting.name);
            return Err(e);
        }
        Ok(waiting)
    }

    /// Lets go of entry `name`, held since [`Outbox::put`]: from now on the outbox's thread
    /// sends it while it waits.
    pub(crate) fn release(&self, name: &str) {
        if let Ok(mut s) = self.sending.lock() {
            s.remove(name);
        }
    }

    /// Writes (or rewrites) the entry, whole or not at all.
    fn write(&self, w: &Waiting) -> Result<(), ExecError> {
        let mut bytes =
            serde_json::to_vec(&w.entry).map_err(|e| ExecError::Storage(format!("encoding an outbox entry: {e}")))?;
        bytes.push(b'\n');
        bytes.extend_from_slice(&w.inline);
        let path = self.dir.join(LOG);
        self.log().put(&w.name, bytes).map_err(|e| ExecError::storage("writing the outbox entry", &path, e))
    }

    /// Entry `name` as it waits.
    fn load(&self, name: &str) -> Option<Waiting> {
        let log = self.log();
        let bytes = log.live.get(name)?;
        let cut = bytes.iter().position(|b| *b == b'\n')?;
        let entry: Entry = serde_json::from_slice(&bytes[..cut]).ok()?;
        Some(Waiting { name: name.to_string(), entry, inline: bytes[cut + 1..].to_vec() })
    }

    /// Makes entry `name` survive the host's crash too (a worker process killed keeps it
    /// without): done for an entry that waits, not on the way of every report. The log is
    /// synced whole, so every entry written before it is too.
    pub(crate) fn sync(&self, name: &str) {
        let files = self.files_dir(name);
        let uploads = std::fs::read_dir(&files).into_iter().flatten().filter_map(|e| Some(e.ok()?.path()));
        let all: Vec<PathBuf> = uploads.chain([files.clone(), self.dir.clone()]).collect();
        for f in all.iter().filter(|f| f.exists()) {
            if let Err(e) = std::fs::File::open(f).and_then(|f| f.sync_all()) {
                tracing::warn!("syncing the outbox entry {}: {e}", f.display());
            }
        }
        if let Err(e) = self.log().sync() {
            tracing::warn!("syncing the outbox log {}: {e}", self.dir.join(LOG).display());
        }
    }

    /// Sends `w`, which no sender holds: its uploads, then its report, tried once. The
    /// entry goes once the coordinator answers the report; it waits when none does. `None`
    /// when another sender holds it now.
    fn send(&self, ctx: &Ctx, w: &mut Waiting) -> Option<Sent> {
        if !self.sending.lock().ok()?.insert(w.name.clone()) {
            return None;
        }
        let sent = if self.upload_held(ctx, w) { self.report_held(ctx, w) } else { Sent::Waiting };
        self.release(&w.name);
        Some(sent)
    }

    /// Uploads what of held entry `w` waits to be uploaded; whether nothing is left to upload.
    pub(crate) fn upload_held(&self, ctx: &Ctx, w: &mut Waiting) -> bool {
        let files = self.files_dir(&w.name);
        match upload(ctx, &w.name, &files, &mut w.entry) {
            Uploads::None => true,
            // What was uploaded is not uploaded again.
            Uploads::Some => {
                if let Err(e) = self.write(w) {
                    tracing::warn!("rewriting the outbox entry {}: {e}", w.name);
                }
                !w.uploads()
            }
            Uploads::Unanswered => false,
        }
    }

    /// Held entry `w`'s report and the bytes of its inline outputs; `None` while an output
    /// waits to be uploaded.
    pub(crate) fn item<'a>(&self, cfg: &crate::WorkerConfig, w: &'a Waiting) -> Option<(ReportItem, &'a [u8])> {
        let entry = &w.entry;
        let mut outcome = match &entry.failure {
            Some((kind, error)) => Outcome::failed(*kind, error.clone()),
            None => Outcome::Completed(Vec::new()),
        };
        let mut inline = Vec::new();
        if let Outcome::Completed(ids) = &mut outcome {
            for p in entry.outputs.iter().flatten() {
                match p {
                    Placed::Inline { id, len } => {
                        inline.push(InlineOutput { id: id.clone(), len: *len });
                        ids.push(id.clone());
                    }
                    Placed::Uploaded { id } => ids.push(id.clone()),
                    Placed::File { .. } => return None,
                }
            }
        }
        let bytes: &[u8] = if inline.is_empty() { &[] } else { &w.inline };
        let report = Report {
            worker: cfg.id.clone(),
            task: entry.task.clone(),
            attempt: entry.attempt,
            secret: entry.secret.clone(),
            outcome,
            log: entry.log.clone(),
        };
        Some((ReportItem { report, inline }, bytes))
    }

    /// Held entry `w`'s report, on its own, tried once.
    fn report_held(&self, ctx: &Ctx, w: &Waiting) -> Sent {
        let Some((item, bytes)) = self.item(&ctx.cfg, w) else { return Sent::Waiting };
        let payload = msg::encode_with_bytes(&ReportCall { reports: vec![item], next: None }, bytes);
        let Some(reply) = call(&ctx.session, &keys::report(&ctx.cfg.cluster), payload)
            .and_then(|p| msg::decode::<msg::ReportReply>(&p).ok())
        else {
            return Sent::Waiting;
        };
        ctx.metrics.artifact_bytes_out.inc_by(bytes.len() as u64);
        self.answered(w, reply.acks.first());
        Sent::Answered
    }

    /// Held entry `w` was answered with `ack`: said when refused, and forgotten.
    pub(crate) fn answered(&self, w: &Waiting, ack: Option<&Ack>) {
        match ack {
            Some(Ack::Ok) => {}
            Some(Ack::Refused(e)) => {
                tracing::warn!(task = %w.entry.task, attempt = w.entry.attempt, "the coordinator refused the report: {e}");
            }
            None => {
                tracing::warn!(task = %w.entry.task, attempt = w.entry.attempt, "the coordinator did not answer the report")
            }
        }
        self.drop_entry(&w.name);
    }

    /// Forgets entry `name`: answered, or its attempt fenced (another attempt owns the task).
    pub(crate) fn drop_entry(&self, name: &str) {
        if let Err(e) = self.log().forget(name) {
            tracing::warn!("forgetting the outbox entry {name} in {}: {e}", self.dir.join(LOG).display());
        }
        self.remove_files(name);
    }

    /// Sends what waits, every [`RESEND_EVERY`], until `stop`.
    pub(crate) fn resend_loop(&self, ctx: &Ctx, stop: &std::sync::atomic::AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            let waiting = self.names();
            ctx.metrics.outbox.set(waiting.len() as i64);
            for name in waiting {
                if stop.load(Ordering::Relaxed) {
                    return;
                }
                if let Some(mut w) = self.load(&name) {
                    let _ = self.send(ctx, &mut w);
                }
            }
            std::thread::sleep(RESEND_EVERY);
        }
    }
}

/// The append-only log of entries, and the entries it holds now.
///
/// A record is `len: u32` (of what follows, hash included), `kind: u8` (1 an entry, 2 an
/// entry forgotten), `name_len: u16`, the name, the entry's bytes (none for a forgotten
/// one), and the first 8 bytes of the blake3 hash of everything from `kind` on; integers
/// little-endian.
struct Log {
    dir: PathBuf,
    file: std::fs::File,
    len: u64,
    /// Each waiting entry's bytes, by name: what the log says now.
    live: std::collections::BTreeMap<String, Vec<u8>>,
    /// Whether an entry now in `live` was synced: a log written anew is synced before it
    /// replaces the old one.
    synced: bool,
}

const ENTRY: u8 = 1;
const FORGOTTEN: u8 = 2;

impl Log {
    /// Reads `dir`'s log back to its last whole record, and cuts off what follows it.
    fn open(dir: &Path) -> std::io::Result<Log> {
        let path = dir.join(LOG);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(e),
        };
        let (live, at) = replay(&bytes);
        let file = std::fs::OpenOptions::new().create(true).append(true).open(&path)?;
        if at < bytes.len() {
            tracing::warn!(
                "the outbox log {} ends in {} bytes of a record a worker did not finish writing: cut off",
                path.display(),
                bytes.len() - at
            );
            file.set_len(at as u64)?;
            file.sync_data()?;
        }
        // Entries read back were written by a worker before this one: as if synced, since a
        // host crash before they were may have lost them, and what is left must stay.
        Ok(Log { dir: dir.to_path_buf(), file, len: at as u64, synced: !live.is_empty(), live })
    }

    fn append(&mut self, kind: u8, name: &str, body: &[u8]) -> std::io::Result<()> {
        use std::io::Write;
        let name_len =
            u16::try_from(name.len()).map_err(|_| std::io::Error::other("an outbox entry's name is too long"))?;
        let mut rec = Vec::with_capacity(4 + 1 + 2 + name.len() + body.len() + 8);
        let len = u32::try_from(1 + 2 + name.len() + body.len() + 8)
            .map_err(|_| std::io::Error::other("an outbox entry is too large for one record"))?;
        rec.extend_from_slice(&len.to_le_bytes());
        rec.push(kind);
        rec.extend_from_slice(&name_len.to_le_bytes());
        rec.extend_from_slice(name.as_bytes());
        rec.extend_from_slice(body);
        let hash = blake3::hash(&rec[4..]);
        rec.extend_from_slice(&hash.as_bytes()[..8]);
        if let Err(e) = self.file.write_all(&rec) {
            // A part written is cut off, so the next record starts where this one did.
            let _ = self.file.set_len(self.len);
            return Err(e);
        }
        self.len += rec.len() as u64;
        Ok(())
    }

    /// Entry `name` is `body` from now on.
    fn put(&mut self, name: &str, body: Vec<u8>) -> std::io::Result<()> {
        self.append(ENTRY, name, &body)?;
        self.live.insert(name.to_string(), body);
        Ok(())
    }

    /// Entry `name` no longer waits; the log is written anew once it is long.
    fn forget(&mut self, name: &str) -> std::io::Result<()> {
        if self.live.remove(name).is_none() {
            return Ok(());
        }
        self.append(FORGOTTEN, name, &[])?;
        if self.live.is_empty() {
            self.synced = false;
        }
        if self.len >= COMPACT_BYTES { self.compact() } else { Ok(()) }
    }

    fn sync(&mut self) -> std::io::Result<()> {
        self.file.sync_data()?;
        self.synced = true;
        Ok(())
    }

    /// Writes the log anew with only the entries that wait, under a temporary name, then
    /// moves it over the old one: the old log stays whole until the new one replaces it.
    fn compact(&mut self) -> std::io::Result<()> {
        let path = self.dir.join(LOG);
        let tmp = self.dir.join(format!("tmp-{}-log", std::process::id()));
        let file = std::fs::OpenOptions::new().create(true).write(true).truncate(true).open(&tmp)?;
        let mut fresh = Log { dir: self.dir.clone(), file, len: 0, live: Default::default(), synced: false };
        let written = (|| {
            for (name, body) in &self.live {
                fresh.append(ENTRY, name, body)?;
            }
            if self.synced {
                fresh.file.sync_data()?;
            }
            std::fs::rename(&tmp, &path)?;
            if self.synced {
                std::fs::File::open(&self.dir)?.sync_all()?;
            }
            Ok(())
        })();
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        self.file = std::fs::OpenOptions::new().append(true).open(&path)?;
        self.len = fresh.len;
        Ok(())
    }
}

/// The entries a log's `bytes` hold, and the length of its whole records.
fn replay(bytes: &[u8]) -> (std::collections::BTreeMap<String, Vec<u8>>, usize) {
    let mut live = std::collections::BTreeMap::new();
    let mut at = 0;
    while let Some((kind, name, body, next)) = record(bytes, at) {
        match kind {
            ENTRY => live.insert(name, body.to_vec()),
            _ => live.remove(&name),
        };
        at = next;
    }
    (live, at)
}

/// The names of the finished attempts that wait in the outbox folder `dir` (a worker's
/// `outbox/`), read without changing it: for operators and tests, while its worker runs or
/// after it stopped.
pub fn waiting_in(dir: &Path) -> std::io::Result<Vec<String>> {
    match std::fs::read(dir.join(LOG)) {
        Ok(bytes) => Ok(replay(&bytes).0.into_keys().collect()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e),
    }
}

/// The whole record at `at` of `bytes` (its kind, name, body and where the next starts), or
/// `None` for an end, a torn record or a damaged one.
fn record(bytes: &[u8], at: usize) -> Option<(u8, String, &[u8], usize)> {
    let len = u32::from_le_bytes(bytes.get(at..at + 4)?.try_into().ok()?) as usize;
    let rec = bytes.get(at + 4..(at + 4).checked_add(len)?)?;
    let (content, hash) = rec.split_at_checked(rec.len().checked_sub(8)?)?;
    if blake3::hash(content).as_bytes()[..8] != *hash {
        return None;
    }
    let (&kind, rest) = content.split_first()?;
    let name_len = u16::from_le_bytes(rest.get(..2)?.try_into().ok()?) as usize;
    let name = std::str::from_utf8(rest.get(2..2 + name_len)?).ok()?.to_string();
    if kind != ENTRY && kind != FORGOTTEN {
        return None;
    }
    Some((kind, name, &rest[2 + name_len..], at + 4 + len))
}

/// What uploading an entry's files came to.
enum Uploads {
    /// Nothing was uploaded (nothing waited, or the coordinator refused one: the attempt
    /// is then reported failed).
    None,
    /// Some were uploaded.
    Some,
    /// No coordinator answered: the rest wait.
    Unanswered,
}

/// Uploads the files of entry `name` from `files`, each marked uploaded as it goes. An upload
/// the coordinator refused fails the attempt.
fn upload(ctx: &Ctx, name: &str, files: &Path, entry: &mut Entry) -> Uploads {
    let (session, cfg) = (&ctx.session, &ctx.cfg);
    let grant = msg::UploadGrant::Lease {
        worker: cfg.id.clone(),
        task: entry.task.clone(),
        attempt: entry.attempt,
        secret: entry.secret.clone(),
    };
    // Names the upload's partial file at the coordinator: one per worker and attempt.
    let tag = format!("{}-{name}", cfg.id);
    let Some(outputs) = entry.outputs.as_mut() else { return Uploads::None };
    let mut done = Uploads::None;
    for p in outputs.iter_mut() {
        let Placed::File { name: file } = p else { continue };
        let file = files.join(&*file);
        match try_upload(session, &cfg.cluster, &file, &tag, &grant) {
            Ok((id, bytes)) => {
                ctx.metrics.artifact_bytes_out.inc_by(bytes);
                let _ = std::fs::remove_file(&file);
                *p = Placed::Uploaded { id };
                done = Uploads::Some;
            }
            Err(UploadError::Unanswered(_)) => return Uploads::Unanswered,
            Err(UploadError::Failed(e)) => {
                entry.outputs = None;
                entry.failure = Some((e.kind(), e.to_string()));
                return Uploads::Some;
            }
        }
    }
    done
}

/// An output of an entry: inline when small, else a file of the entry's folder `dir` (made
/// when the first such output comes).
fn place(dir: &Path, i: usize, out: Output, workdir: &Path, inline: &mut Vec<u8>) -> Result<Placed, ExecError> {
    let room =
        |inline: &Vec<u8>| msg::INLINE_REPORT_BYTES.saturating_sub(inline.len() as u64).min(msg::INLINE_OUTPUT_BYTES);
    let name = format!("output-{i}");
    let to = dir.join(&name);
    let folder = || std::fs::create_dir_all(dir).map_err(|e| ExecError::storage("creating the outbox folder", dir, e));
    match out {
        Output::Bytes(b) => {
            if b.len() as u64 <= room(inline) {
                inline.extend_from_slice(&b);
                return Ok(Placed::Inline { id: ArtifactId::of(&b), len: b.len() as u64 });
            }
            folder()?;
            std::fs::write(&to, &b).map_err(|e| ExecError::storage("writing output", &to, e))?;
        }
        Output::File(f) => {
            let len = std::fs::metadata(&f).map_err(|e| ExecError::storage("reading output", &f, e))?.len();
            if len <= room(inline) {
                let b = std::fs::read(&f).map_err(|e| ExecError::storage("reading output", &f, e))?;
                inline.extend_from_slice(&b);
                return Ok(Placed::Inline { id: ArtifactId::of(&b), len });
            }
            folder()?;
            // The attempt's own files move; anything else (a cached input passed on) is copied.
            let moved = f.starts_with(workdir) && std::fs::rename(&f, &to).is_ok();
            if !moved {
                std::fs::copy(&f, &to).map_err(|e| ExecError::storage("copying output", &f, e))?;
            }
        }
    }
    Ok(Placed::File { name })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_outputs_ride_inline_up_to_the_report_budget_and_the_rest_wait_as_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let (entry, work) = (dir.path().join("entry"), dir.path().join("work"));
        std::fs::create_dir_all(&entry).expect("entry");
        std::fs::create_dir_all(&work).expect("work");
        let mut inline = Vec::new();
        let per = msg::INLINE_OUTPUT_BYTES as usize;
        let big = place(&entry, 0, Output::Bytes(vec![1u8; per + 1]), &work, &mut inline).expect("placed");
        assert!(matches!(big, Placed::File { .. }), "over the per-output bound");
        let fits = (msg::INLINE_REPORT_BYTES / msg::INLINE_OUTPUT_BYTES) as usize;
        for k in 0..fits {
            let bytes = vec![k as u8; per];
            let p = place(&entry, k + 1, Output::Bytes(bytes.clone()), &work, &mut inline).expect("placed");
            assert!(matches!(p, Placed::Inline { ref id, len } if *id == ArtifactId::of(&bytes) && len == per as u64));
        }
        let full = place(&entry, fits + 1, Output::Bytes(vec![9u8]), &work, &mut inline).expect("placed");
        assert!(matches!(full, Placed::File { .. }), "the report is full");
        assert_eq!(inline.len() as u64, msg::INLINE_REPORT_BYTES);
        // The attempt's own file moves into the entry; any other is copied, and stays.
        let (own, other) = (work.join("own.bin"), dir.path().join("cached.bin"));
        std::fs::write(&own, vec![3u8; per + 1]).expect("own");
        std::fs::write(&other, vec![4u8; per + 1]).expect("other");
        let Placed::File { name } = place(&entry, 90, Output::File(own.clone()), &work, &mut inline).expect("own")
        else {
            panic!("a big file waits as a file")
        };
        assert!(!own.exists() && entry.join(name).exists(), "the attempt's file was not moved");
        place(&entry, 91, Output::File(other.clone()), &work, &mut inline).expect("other");
        assert!(other.exists() && entry.join("output-91").exists(), "a file not the attempt's own was moved");
    }

    #[test]
    fn an_entry_is_whole_or_absent_and_what_a_half_written_one_left_goes_at_open() {
        let dir = tempfile::tempdir().expect("tmp");
        let outbox_dir = dir.path().join("outbox");
        std::fs::create_dir_all(outbox_dir.join("attempt-x-1.files")).expect("files without their entry");
        std::fs::write(outbox_dir.join("tmp-99-0"), b"half").expect("a half-written entry");
        let outbox = Outbox::open(outbox_dir.clone()).expect("open");
        assert!(!outbox_dir.join("tmp-99-0").exists() && !outbox_dir.join("attempt-x-1.files").exists());
        assert_eq!(outbox.len(), 0);
        let task = TaskId { pipeline: "p".into(), revision: 1, stage: "a".into(), shard: 0 };
        let lease: Lease = serde_json::from_value(serde_json::json!({
            "task": task, "attempt": 2, "secret": "", "shards": 1, "heartbeat_ms": 100, "inputs": [],
            "checkpoint": null, "input_groups": [],
            "stage": protocol::PipelineSpec::parse(
                "name = \"p\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\n", "t").expect("spec").stages[0],
        }))
        .expect("a lease");
        let big = vec![7u8; msg::INLINE_OUTPUT_BYTES as usize + 1];
        let outputs = vec![Output::Bytes(b"out".to_vec()), Output::Bytes(big.clone())];
        let w = outbox.put(&lease, Ok(outputs), vec!["line".into()], dir.path()).expect("put");
        assert!(w.uploads(), "the big output waits to be uploaded");
        assert_eq!(outbox.len(), 1);
        let read = outbox.load(w.name()).expect("the entry reads back");
        assert_eq!((&read.entry.task, read.entry.attempt, &read.entry.log), (&task, 2, &vec!["line".to_string()]));
        assert_eq!(read.inline, b"out");
        assert_eq!(std::fs::read(outbox.files_dir(w.name()).join("output-1")).expect("the big output"), big);
        assert_eq!(waiting_in(&outbox_dir).expect("read"), vec![w.name().to_string()]);
        outbox.drop_entry(w.name());
        assert_eq!(outbox.len(), 0);
        assert!(!outbox.files_dir(w.name()).exists());
        assert!(waiting_in(&outbox_dir).expect("read").is_empty());
    }

    /// Entries put and forgotten read back as they were left; a record a worker was killed
    /// writing is cut off (and the log goes on after the last whole one); a long log is
    /// written anew with only what waits; entries of the layout before move into the log.
    #[test]
    fn the_log_reads_back_its_whole_records_cuts_a_torn_one_and_is_written_anew_when_long() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join(LOG);
        let mut log = Log::open(dir.path()).expect("open");
        log.put("a", b"{}\nA".to_vec()).expect("a");
        log.put("b", b"{}\nB".to_vec()).expect("b");
        log.put("a", b"{}\nA2".to_vec()).expect("a again");
        log.forget("b").expect("forget b");
        let whole = std::fs::metadata(&path).expect("log").len();
        // A record cut short, as by a kill mid-write.
        let mut torn = std::fs::read(&path).expect("log");
        let keep = torn.len();
        log.put("c", b"{}\nC".to_vec()).expect("c");
        torn.extend_from_slice(&std::fs::read(&path).expect("log")[keep..][..9]);
        std::fs::write(&path, &torn).expect("tear");
        drop(log);
        let mut log = Log::open(dir.path()).expect("reopen");
        assert_eq!(log.live.keys().collect::<Vec<_>>(), ["a"]);
        assert_eq!(log.live["a"], b"{}\nA2");
        assert_eq!(std::fs::metadata(&path).expect("log").len(), whole, "the torn record was not cut off");
        log.put("d", b"{}\nD".to_vec()).expect("d after the cut");
        // A damaged record is not read back either, nor what follows it.
        let mut bytes = std::fs::read(&path).expect("log");
        let end = bytes.len();
        bytes[end - 3] ^= 1;
        std::fs::write(&path, &bytes).expect("damage");
        assert_eq!(waiting_in(dir.path()).expect("read"), ["a"]);
        std::fs::write(&path, &torn[..whole as usize]).expect("undamaged");
        drop(log);
        // Long: written anew with only the entry that waits.
        let mut log = Log::open(dir.path()).expect("reopen");
        let big = vec![7u8; 1 << 20];
        for k in 0..5 {
            log.put(&format!("big-{k}"), big.clone()).expect("big");
            log.forget(&format!("big-{k}")).expect("forget big");
        }
        let len = std::fs::metadata(&path).expect("log").len();
        assert!(len < 2 << 20, "a log of {len} bytes was not written anew");
        assert_eq!(len, log.len);
        drop(log);
        assert_eq!(waiting_in(dir.path()).expect("read"), ["a"]);
        // An entry of the layout before (one file an entry) moves into the log.
        std::fs::write(dir.path().join("attempt-old-1.entry"), b"{}\nOLD").expect("old entry");
        let outbox = Outbox::open(dir.path().to_path_buf()).expect("open");
        assert_eq!(outbox.names(), ["a", "attempt-old-1"]);
        assert!(!dir.path().join("attempt-old-1.entry").exists());
        assert_eq!(outbox.log().live["attempt-old-1"], b"{}\nOLD");
    }
}
