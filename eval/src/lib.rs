//! Closed-loop rollouts of trained policies in the simulator, as task kinds of the worker
//! daemon: `eval` (rollouts by generalization level, [`eval`]) and `chain` (long-horizon
//! activities as chains of tasks, [`chain`], their steps from a [`planner`]). The pieces
//! both share are in [`rollout`] (actors, the stage's policies and videos) and [`placement`]
//! (where a stage's policies run: in process, or on a [`policy_server`] over Zenoh).

pub mod chain;
pub mod eval;
pub mod placement;
pub mod planner;
pub mod policy_server;
pub mod rollout;

pub use chain::Chain;
pub use eval::{Eval, EvalMetrics};
pub use protocol::records::{EpisodeRecord, TaskTiming};
