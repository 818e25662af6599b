//! The gen2act trainer: the video-conditioned policy of Gen2Act and its baselines (RT1,
//! RT1-GC, Gen2Act without the track loss, a Vid2Robot-style policy), co-training mixtures,
//! checkpoints and inference, in burn 0.22 on its `flex` CPU backend.
//!
//! A library that reads demos from memory and writes checkpoint files; it never talks to the
//! network or the store. The `training` crate (and the local `g2a train`) decode MCAP artifacts into
//! [`data::Demo`]s and hand them over.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod fused;
pub mod memory;
pub mod model;
pub mod policy;
pub mod synthetic;
pub mod train;

pub use checkpoint::{Checkpoint, CheckpointMeta, LossPoint};
pub use config::{Conditioning, MixtureComponent, TrainerConfig, VARIANTS, Variant};
pub use data::{Demo, Image, TrackSet, TrainSet};
pub use error::TrainError;
pub use policy::{Decode, EnvCondition, Policy};
pub use train::{Observer, Quiet, StepReport, TrainRun, TrainSummary, train};
