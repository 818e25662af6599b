//! The gen2act trainer: the video-conditioned policy, its baselines, co-training
//! mixtures, checkpoints and inference, in burn.
//!
//! A library that reads datasets from files and writes checkpoints; it never talks to the
//! network or the store. It arrives with its own issue; for now it holds its place and
//! shares the action tokenizer of `protocol` with the simulator.
