//! What an executor is, and what it gets for one attempt.

use std::path::{Path, PathBuf};

use protocol::ArtifactId;
use protocol::msg::{self, FailureKind, Lease};

/// Why an attempt failed, as the executor or the daemon knows it. Its kind travels to the
/// coordinator, which retries on it ([`FailureKind`]): everything but bad input is retried.
/// Each is built where the failure is known: by hand, or from a library error that knows
/// its kind ([`protocol::Classified`], through `?`); a bare string is not an `ExecError`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ExecError {
    /// The task's inputs or parameters are wrong in a way any worker would find.
    #[error("{0}")]
    BadInput(String),
    /// This worker cannot run the task; another may.
    #[error("{0}")]
    Worker(String),
    /// A call or a transfer failed, or the lease is gone.
    #[error("{0}")]
    Transport(String),
    /// A file could not be read or written.
    #[error("{0}")]
    Storage(String),
    /// Anything else the executor met.
    #[error("{0}")]
    Failed(String),
}

impl ExecError {
    /// The kind the coordinator decides a retry on.
    pub fn kind(&self) -> FailureKind {
        match self {
            ExecError::BadInput(_) => FailureKind::BadInput,
            ExecError::Worker(_) => FailureKind::Worker,
            ExecError::Transport(_) => FailureKind::Transport,
            ExecError::Storage(_) => FailureKind::Storage,
            ExecError::Failed(_) => FailureKind::Executor,
        }
    }

    /// The same error, its message prefixed with `what` (where it happened), its kind kept.
    pub fn context(self, what: impl std::fmt::Display) -> Self {
        ExecError::new(self.kind(), format!("{what}: {self}"))
    }

    /// A failure of `kind`.
    pub fn new(kind: FailureKind, message: impl Into<String>) -> Self {
        let m = message.into();
        match kind {
            FailureKind::BadInput => ExecError::BadInput(m),
            FailureKind::Worker => ExecError::Worker(m),
            FailureKind::Transport => ExecError::Transport(m),
            FailureKind::Storage => ExecError::Storage(m),
            FailureKind::Executor => ExecError::Failed(m),
        }
    }

    /// A file at `path` that could not be `what` (read, written...).
    pub fn storage(what: &str, path: &Path, e: impl std::fmt::Display) -> Self {
        ExecError::Storage(format!("{what} {}: {e}", path.display()))
    }
}

/// A library error that knows its kind (the simulator's, the trainer's) keeps it.
impl<E: protocol::Classified> From<E> for ExecError {
    fn from(e: E) -> Self {
        ExecError::new(e.kind(), e.to_string())
    }
}

/// Where a failure happened, its kind kept: `Episode::read(&path).context("input 3")?`.
pub trait Context<T> {
    /// The error as an [`ExecError`] of its own kind, its message prefixed with `what`.
    fn context(self, what: impl std::fmt::Display) -> Result<T, ExecError>;
}

impl<T, E: Into<ExecError>> Context<T> for Result<T, E> {
    fn context(self, what: impl std::fmt::Display) -> Result<T, ExecError> {
        self.map_err(|e| e.into().context(what))
    }
}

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
    pub(crate) checkpoint: &'a (dyn Fn(&Path) -> Result<(), ExecError> + Sync),
    pub(crate) fetch: &'a (dyn Fn(&ArtifactId) -> Result<PathBuf, ExecError> + Sync),
    /// Extra state shared by the worker's executors (a Zenoh session for external services).
    pub session: &'a zenoh::Session,
    /// The cluster name.
    pub cluster: &'a str,
    /// The cluster token, for the calls an executor makes to other workers' services.
    pub token: &'a protocol::Token,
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
    pub fn checkpoint(&self, file: &Path) -> Result<(), ExecError> {
        (self.checkpoint)(file)
    }

    /// An output made of `bytes`: kept in memory when it is small enough to ride in the
    /// report (no file made and removed per attempt), else written into the working folder
    /// as `name`.
    pub fn output(&self, name: &str, bytes: &[u8]) -> Result<Output, ExecError> {
        if bytes.len() as u64 <= msg::INLINE_OUTPUT_BYTES {
            return Ok(Output::Bytes(bytes.to_vec()));
        }
        let p = self.workdir.join(name);
        std::fs::write(&p, bytes).map_err(|e| ExecError::storage("writing output", &p, e))?;
        Ok(Output::File(p))
    }

    /// An output of `value` as pretty JSON (see [`TaskContext::output`]).
    pub fn output_json(&self, name: &str, value: &impl serde::Serialize) -> Result<Output, ExecError> {
        let bytes = serde_json::to_vec_pretty(value)
            .map_err(|e| ExecError::Failed(format!("encoding output {name} as JSON: {e}")))?;
        self.output(name, &bytes)
    }

    /// The verified file of artifact `id` (usually one of the lease's inputs), from the
    /// worker's cache or downloaded into it: executors fetch only what they use.
    pub fn fetch(&self, id: &ArtifactId) -> Result<PathBuf, ExecError> {
        (self.fetch)(id)
    }

    /// Input `i` of the lease, fetched.
    pub fn input(&self, i: usize) -> Result<PathBuf, ExecError> {
        let id = self.lease.inputs.get(i).ok_or_else(|| ExecError::BadInput(format!("the task has no input {i}")))?;
        self.fetch(id)
    }

    /// The error of an executor handed a stage of another kind than its own (the worker
    /// runs a task with the executor of its kind, so this is a bug).
    pub fn not_mine(&self, kind: &str) -> ExecError {
        ExecError::Worker(format!("internal error: the `{kind}` executor was given a `{}` stage", self.stage.kind()))
    }

    /// This task's share of `items`: item `i` of `n` when `i % shards == shard`, so the
    /// shards of a stage are disjoint and cover everything.
    pub fn my_share<T: Clone>(&self, items: &[T]) -> Vec<T> {
        let (shard, shards) = (self.lease.task.shard as usize, self.lease.shards.max(1) as usize);
        items.iter().enumerate().filter(|(i, _)| i % shards == shard).map(|(_, x)| x.clone()).collect()
    }

    /// Reads input `i` into memory.
    pub fn read_input(&self, i: usize) -> Result<Vec<u8>, ExecError> {
        let p = self.input(i)?;
        std::fs::read(&p).map_err(|e| ExecError::storage("reading input", &p, e))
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
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError>;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A library error that says its kind, as the simulator's and the trainer's do.
    #[derive(Debug)]
    struct Full(FailureKind);

    impl std::fmt::Display for Full {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "the disk is full")
        }
    }

    impl protocol::Classified for Full {
        fn kind(&self) -> FailureKind {
            self.0
        }
    }

    fn read(kind: FailureKind) -> Result<(), Full> {
        Err(Full(kind))
    }

    #[test]
    fn a_library_error_keeps_its_kind_through_question_mark_and_context() {
        for kind in [
            FailureKind::BadInput,
            FailureKind::Worker,
            FailureKind::Transport,
            FailureKind::Storage,
            FailureKind::Executor,
        ] {
            let run = || -> Result<(), ExecError> {
                read(kind)?;
                Ok(())
            };
            let e = run().expect_err("fails");
            assert_eq!((e.kind(), e.to_string().as_str()), (kind, "the disk is full"));
            let e = read(kind).context("input 3").expect_err("fails");
            assert_eq!((e.kind(), e.to_string().as_str()), (kind, "input 3: the disk is full"));
            assert_eq!(ExecError::new(kind, "x").kind(), kind);
        }
    }
}
