//! One module per top-level subcommand.

pub mod bench;
pub mod bench_scheduler;
pub mod cluster;
pub mod datagen;
pub mod demo;
pub mod sim;
