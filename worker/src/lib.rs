//! The gen2act worker daemon: joins the cluster with its capabilities, leases tasks,
//! runs executors (simulation, data generation, training, evaluation), heartbeats and
//! uploads artifacts.
//!
//! It will wrap `sim_workers` and `trainer` as executors; they never know about Zenoh or
//! sled. The daemon arrives with the scheduler issue; for now the crate holds its place.
