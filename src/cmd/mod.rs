//! One module per top-level subcommand.

pub mod bench;
pub mod datagen;
pub mod demo;
pub mod sim;
