//! The simulator's error type. Every variant names the thing that went wrong and the fix.

use std::path::PathBuf;

/// Errors of the simulator library.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The task suite file is malformed or inconsistent.
    #[error("task suite {origin}: {message}")]
    Suite {
        /// The file (or `builtin suite.toml`).
        origin: String,
        /// What is wrong, with line and column where the parser knows them.
        message: String,
    },
    /// A task name that the suite does not define.
    #[error("unknown task `{name}`; the suite's tasks are: {known} (see `g2a sim tasks`)")]
    UnknownTask {
        /// The name asked for.
        name: String,
        /// The names that exist.
        known: String,
    },
    /// A level or split name that does not exist.
    #[error("unknown level `{0}`; use train, teleop, MG, G, OTG or MTG")]
    UnknownLevel(String),
    /// A task asked for in a level that does not contain it.
    #[error("task `{task}` is not part of {split}; {split} has: {tasks}")]
    TaskNotInLevel {
        /// The task.
        task: String,
        /// The split or level.
        split: String,
        /// The tasks it has.
        tasks: String,
    },
    /// A seed range that is empty or overflows.
    #[error("seed range {0} is empty or overflows; give START..END with START < END, or a count")]
    BadSeeds(String),
    /// A scene distribution too crowded to place a task's objects.
    #[error(
        "scene `{scene}` has no room for the {what} of task `{task}` (seed {seed}, {attempts} draws); widen its object_region or lower its distractors"
    )]
    NoRoom {
        /// The scene distribution.
        scene: String,
        /// The task.
        task: String,
        /// The seed.
        seed: u64,
        /// What did not fit.
        what: String,
        /// Draws tried.
        attempts: u32,
    },
    /// MuJoCo refused a model.
    #[error("MuJoCo could not load the scene model ({what}): {message}")]
    Model {
        /// Which model.
        what: String,
        /// MuJoCo's message.
        message: String,
    },
    /// A model file could not be read or parsed.
    #[error("MuJoCo could not load {}: {message}; check that the file is valid MJCF", path.display())]
    ModelFile {
        /// The file.
        path: PathBuf,
        /// MuJoCo's message.
        message: String,
    },
    /// The model lacks a body, joint, site or camera the simulator needs.
    #[error("the scene model has no {kind} named `{name}`; it must come from the tabletop scene builder")]
    MissingElement {
        /// body, joint, site, geom, camera or actuator.
        kind: &'static str,
        /// The name.
        name: String,
    },
    /// No EGL library or device for headless rendering.
    #[error(
        "headless rendering is unavailable: {0}. Install Mesa's EGL (`apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1`, or run scripts/setup.sh)"
    )]
    Egl(String),
    /// Rendering failed after the context was created.
    #[error("rendering failed: {0}")]
    Render(String),
    /// An action that does not fit the suite's action space (in the message, not a `source`,
    /// as for `Io`).
    #[error("invalid action: {0}")]
    Action(protocol::ActionError),
    /// A file could not be read or written.
    // The io error is in the message and not a `source` (which error chains print again).
    #[error("{what} failed for {}: {cause}", path.display())]
    Io {
        /// What was being done.
        what: String,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// A generation request that the built-in generator cannot serve (no scene behind the
    /// first frame, a frame count or rate out of range).
    #[error("video generation request: {0}")]
    Request(String),
    /// A video generator failed or broke its contract.
    #[error("video generator {generator}: {message}")]
    Generator {
        /// The generator.
        generator: String,
        /// What went wrong.
        message: String,
    },
    /// An episode file is not a valid gen2act MCAP recording.
    #[error("{} is not a valid episode recording: {message}", path.display())]
    Episode {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl From<protocol::ActionError> for SimError {
    fn from(e: protocol::ActionError) -> Self {
        SimError::Action(e)
    }
}

impl protocol::Classified for SimError {
    /// A scene, task, level, seed range, model or recording that is wrong is bad input: any
    /// worker would find it so. A worker that cannot render is that worker's failure; a file
    /// it cannot read or write is storage; a video model served elsewhere that fails or
    /// breaks its contract is transport.
    fn kind(&self) -> protocol::FailureKind {
        use protocol::FailureKind as K;
        match self {
            SimError::Suite { .. }
            | SimError::UnknownTask { .. }
            | SimError::UnknownLevel(_)
            | SimError::TaskNotInLevel { .. }
            | SimError::BadSeeds(_)
            | SimError::NoRoom { .. }
            | SimError::Model { .. }
            | SimError::ModelFile { .. }
            | SimError::MissingElement { .. }
            | SimError::Action(_)
            | SimError::Episode { .. }
            | SimError::Request(_) => K::BadInput,
            SimError::Egl(_) | SimError::Render(_) => K::Worker,
            SimError::Io { .. } => K::Storage,
            SimError::Generator { .. } => K::Transport,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{Classified, FailureKind};

    #[test]
    fn a_worker_that_cannot_render_is_its_own_failure_and_a_bad_scene_is_any_workers() {
        assert_eq!(SimError::Egl("no display".into()).kind(), FailureKind::Worker);
        assert_eq!(
            SimError::UnknownTask { name: "juggle".into(), known: "pick_block".into() }.kind(),
            FailureKind::BadInput
        );
        let io = SimError::Io { what: "writing".into(), path: "x".into(), cause: std::io::Error::other("full") };
        assert_eq!(io.kind(), FailureKind::Storage);
        let model = SimError::Generator { generator: "zenoh/wan".into(), message: "no answer".into() };
        assert_eq!(model.kind(), FailureKind::Transport);
        assert_eq!(SimError::Request("asked for 0 frames".into()).kind(), FailureKind::BadInput);
    }
}
