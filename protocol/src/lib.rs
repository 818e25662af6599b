//! The contract between gen2act's parts: the end-effector action space and its RT-1 style
//! tokenizer (shared by the simulator, the trainer and the evaluation); pipeline and stage
//! specs; task, lease, heartbeat and report messages with their versioned wire encoding;
//! key expressions; artifact ids and task keys.
//!
//! This crate has no heavy dependencies and performs no I/O beyond reading a spec file.

pub mod action;
pub mod auth;
pub mod ids;
pub mod matrix;
pub mod msg;
pub mod records;
pub mod rng;
pub mod spec;
pub mod stage;

pub use action::{Action, ActionDim, ActionError, ActionSpace};
pub use auth::{LeaseSecret, Token};
pub use ids::{ArtifactId, TaskId, TaskKey};
pub use msg::{Classified, FailureKind};
pub use spec::{Capability, PipelineSpec, SpecError, StageSpec};
pub use stage::Stage;
