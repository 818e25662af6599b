//! The gen2act coordinator: the scheduler of pipelines, stages and tasks as a pure state
//! machine (`sm`), its persistence behind a store trait with the sled backend (`store`), the
//! content-addressed artifact store beside it (`blobs`), its Zenoh service (`service`), the
//! proofs its calls must show (`auth`), and its HTTP side with Prometheus metrics (`metrics`).
//!
//! It never links MuJoCo or burn. The state machine performs no I/O and reads no clock:
//! time is an input, so every interleaving can be tested.

pub mod auth;
pub mod blobs;
pub mod metrics;
pub mod service;
pub mod sm;
pub mod store;

pub use sm::{Changes, Config, Event, Reply, Scheduler, State, TaskRec, TaskState};
pub use store::{SledStore, Store, StoreError};
