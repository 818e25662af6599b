//! The MuJoCo tabletop simulator of gen2act: the task suite, seeded scene generation,
//! end-effector control through differential IK, the scripted expert and teleop operator,
//! headless rendering (RGB, depth, segmentation) and MCAP episode recording.
//!
//! This crate is a library that takes inputs and writes files. It never talks to the
//! network, the coordinator or the artifact store; the worker daemon wraps it.

pub mod control;
pub mod datagen;
pub mod env;
pub mod episode;
pub mod error;
pub mod human;
pub mod lk;
pub mod operator;
pub mod pair;
pub mod plan;
mod pool;
pub mod preview;
pub mod record;
pub mod render;
pub mod rng {
    //! The deterministic generator, shared with the trainer through `protocol`.
    pub use protocol::rng::*;
}
pub mod scene;
pub mod suite;
pub mod tracks;

pub use env::{EndReason, Env, RobotState, StepOutcome};
pub use episode::Episode;
pub use error::SimError;
pub use human::{GeneratedVideo, GenerationRequest, Plausibility, SimHumanConfig, SimHumanGenerator, VideoGenerator};
pub use lk::LucasKanade;
pub use operator::{Expert, Operator, OperatorKind, Replay, Teleop};
pub use record::{EpisodeJob, RecordSettings, Recorded, record_many, run_episode};
pub use render::{DepthSeg, Frame, RenderQuality, Renderer, ViewTweaks};
pub use scene::{SceneSpec, SceneState};
pub use suite::{Activity, Family, Level, Split, Suite, Task};
pub use tracks::{Query, TrackError, Tracker, Tracks};
