//! What an executor is, and what it gets for one attempt.

use std::path::{Path, PathBuf};

use protocol::ArtifactId;
use protocol::msg::{self, Lease};

/// What an executor gets for one attempt.
pub struct TaskContext<'a> {
    /// The lease: task, attempt, stage spec, shards, inputs.
    pub lease: &'a Lease,
    /// The stage's parameters, parsed as its kind's.
    pub stage: protocol::Stage,
    /// The slot's working folder, empty when the attempt starts; emptied again once the
    /// outputs are uploaded.
    pub workdir: PathBuf,
    /// The checkpoint an earlier attempt left (verified), to resume from.
    pub resume: Option<PathBuf>,
    pub(crate) progress: &'a (dyn Fn(f64, &str) + Sync),
    pub(crate) checkpoint: &'a (dyn Fn(&Path) -> Result<(), String> + Sync),
    pub(crate) fetch: &'a (dyn Fn(&ArtifactId) -> Result<PathBuf, String> + Sync),
    /// Extra state shared by the worker's executors (a Zenoh session for external services).
    pub session: &'a zenoh::Session,
    /// The cluster name.
    pub cluster: &'a str,
}

impl<'a> TaskContext<'a> {
    /// Reports progress (0 to 1) and a status line; call it at least every few heartbeat
    /// periods, or the lease is given up as hung.
    pub fn progress(&self, done: f64, message: &str) {
        (self.progress)(done, message)
    }

    /// Uploads `file` as this task's checkpoint; a later attempt of the task (after this
    /// worker is lost, say) gets it as [`TaskContext::resume`]. Returns once the coordinator
    /// has recorded it; an error means the lease is gone or the upload failed.
    pub fn checkpoint(&self, file: &Path) -> Result<(), String> {
        (self.checkpoint)(file)
    }

    /// An output made of `bytes`: kept in memory when it is small enough to ride in the
    /// report (no file made and removed per attempt), else written into the working folder
    /// as `name`.
    pub fn output(&self, name: &str, bytes: &[u8]) -> Result<Output, String> {
        if bytes.len() as u64 <= msg::INLINE_OUTPUT_BYTES {
            return Ok(Output::Bytes(bytes.to_vec()));
        }
        let p = self.workdir.join(name);
        std::fs::write(&p, bytes).map_err(|e| format!("writing output {}: {e}", p.display()))?;
        Ok(Output::File(p))
    }

    /// The verified file of artifact `id` (usually one of the lease's inputs), from the
    /// worker's cache or downloaded into it: executors fetch only what they use.
    pub fn fetch(&self, id: &ArtifactId) -> Result<PathBuf, String> {
        (self.fetch)(id)
    }

    /// Input `i` of the lease, fetched.
    pub fn input(&self, i: usize) -> Result<PathBuf, String> {
        let id = self.lease.inputs.get(i).ok_or_else(|| format!("the task has no input {i}"))?;
        self.fetch(id)
    }

    /// The error of an executor handed a stage of another kind than its own (the worker
    /// runs a task with the executor of its kind, so this is a bug).
    pub fn not_mine(&self, kind: &str) -> String {
        format!("internal error: the `{kind}` executor was given a `{}` stage", self.stage.kind())
    }

    /// This task's share of `items`: item `i` of `n` when `i % shards == shard`, so the
    /// shards of a stage are disjoint and cover everything.
    pub fn my_share<T: Clone>(&self, items: &[T]) -> Vec<T> {
        let (shard, shards) = (self.lease.task.shard as usize, self.lease.shards.max(1) as usize);
        items.iter().enumerate().filter(|(i, _)| i % shards == shard).map(|(_, x)| x.clone()).collect()
    }

    /// Reads input `i` into memory.
    pub fn read_input(&self, i: usize) -> Result<Vec<u8>, String> {
        let p = self.input(i)?;
        std::fs::read(&p).map_err(|e| format!("reading input {}: {e}", p.display()))
    }
}

/// One output of an attempt.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// A file, usually in the working folder.
    File(PathBuf),
    /// Bytes in memory (see [`TaskContext::output`]).
    Bytes(Vec<u8>),
}

impl From<PathBuf> for Output {
    fn from(p: PathBuf) -> Self {
        Output::File(p)
    }
}

/// Something that runs one kind of task.
pub trait Executor: Send + Sync {
    /// The stage kind it runs.
    fn kind(&self) -> &str;
    /// Runs one attempt; returns the output files (usually in the working folder), in a
    /// deterministic order.
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, String>;
}
