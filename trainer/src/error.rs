//! The trainer's errors: each names the thing at fault and what to do about it.

use std::path::PathBuf;

/// Errors from configuring, loading data, training and loading checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A configuration that does not parse or whose sizes do not fit together.
    #[error("{origin}: {message}")]
    Config {
        /// File or name of the configuration.
        origin: String,
        /// What is wrong.
        message: String,
    },
    /// Training data that cannot be used.
    #[error("training data: {0}")]
    Data(String),
    /// A checkpoint that cannot be read or does not fit.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The loss became NaN or infinite; the last good checkpoint is kept.
    #[error(
        "the loss is not finite at step {step} (bc {bc}, track {track}); training stopped, the last good checkpoint is {}",
        last_checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none (no checkpoint was written yet)".into())
    )]
    NotFinite {
        /// The step.
        step: u64,
        /// Behaviour-cloning loss.
        bc: f32,
        /// Track loss.
        track: f32,
        /// The last checkpoint written before it.
        last_checkpoint: Option<PathBuf>,
    },
    /// A file that could not be read or written.
    // The io error is in the message and not a `source` (which error chains print again).
    #[error("{what} {path}: {cause}")]
    Io {
        /// What was being done.
        what: String,
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: std::io::Error,
    },
    /// What this host cannot do as it is set up (its environment's backend or thread
    /// settings, its threads): another host may.
    #[error("{origin}: {message}")]
    Host {
        /// The setting or resource.
        origin: String,
        /// What is wrong.
        message: String,
    },
    /// A training whose estimated memory exceeds what the host has available.
    #[error(
        "configuration {config} at batch {batch} needs about {need_gib:.1} GiB to train (an estimate), and this host has {available_gib:.1} GiB available; {advice}, or set train.episode_samples (each episode's images encoded once for several of its steps), or train on a larger host"
    )]
    Memory {
        /// The configuration's name.
        config: String,
        /// Its batch.
        batch: usize,
        /// The estimate, GiB.
        need_gib: f64,
        /// Available memory, GiB.
        available_gib: f64,
        /// The largest batch that fits, if any.
        advice: String,
    },
    /// The caller asked training to stop (its lease was lost, say).
    #[error("training stopped at step {0} on request")]
    Stopped(u64),
    /// The observer could not take a checkpoint (its upload failed, say); the run stops.
    #[error("checkpoint of step {step}: {message}")]
    Observer {
        /// The step of the checkpoint.
        step: u64,
        /// What kind of failure the observer met.
        kind: protocol::FailureKind,
        /// What it says.
        message: String,
    },
}

impl protocol::Classified for TrainError {
    /// A configuration, data or checkpoint that does not fit is bad input; a training too
    /// large for this host, or a backend or threads this host lacks, is this worker's failure
    /// (another may run it); a file is storage; a run stopped on request has lost its lease;
    /// a loss that is not finite is the run's own failure.
    fn kind(&self) -> protocol::FailureKind {
        use protocol::FailureKind as K;
        match self {
            TrainError::Config { .. } | TrainError::Data(_) | TrainError::Checkpoint { .. } => K::BadInput,
            TrainError::NotFinite { .. } => K::Executor,
            TrainError::Io { .. } => K::Storage,
            TrainError::Memory { .. } | TrainError::Host { .. } => K::Worker,
            TrainError::Stopped(_) => K::Transport,
            TrainError::Observer { kind, .. } => *kind,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{Classified, FailureKind};

    #[test]
    fn a_training_too_large_for_the_host_may_run_on_another_and_a_bad_configuration_on_none() {
        let memory = TrainError::Memory {
            config: "paper".into(),
            batch: 32,
            need_gib: 246.0,
            available_gib: 20.0,
            advice: "use batch 1".into(),
        };
        assert_eq!(memory.kind(), FailureKind::Worker);
        let config = TrainError::Config { origin: "stage `p`".into(), message: "model.patch".into() };
        assert_eq!(config.kind(), FailureKind::BadInput);
        assert!(!config.kind().retryable() && memory.kind().retryable());
        let host =
            TrainError::Host { origin: "G2A_DEVICE".into(), message: "`cuda` is not a backend of this build".into() };
        assert_eq!(host.kind(), FailureKind::Worker);
        let lost = TrainError::Observer { step: 4, kind: FailureKind::Transport, message: "the lease is gone".into() };
        assert_eq!(
            (lost.kind(), lost.to_string().as_str()),
            (FailureKind::Transport, "checkpoint of step 4: the lease is gone")
        );
    }
}
