//! The contract between gen2act's parts: the end-effector action space and its RT-1 style
//! tokenizer, shared by the simulator (which records binned actions), the trainer (which
//! predicts bins) and the evaluation (which decodes them). Later: job and pipeline specs,
//! lease messages, key expressions and artifact ids.
//!
//! This crate has no heavy dependencies and performs no I/O.

pub mod action;

pub use action::{Action, ActionDim, ActionError, ActionSpace};
