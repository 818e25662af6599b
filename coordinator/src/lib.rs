//! The gen2act coordinator: the scheduler of pipelines, stages and tasks as a pure state
//! machine, its sled persistence, its Zenoh service and its HTTP side (metrics, dashboard).
//!
//! It never links MuJoCo or burn. Its work arrives with the issue "Coordinator, worker
//! daemons, artifact store and the job CLI over Zenoh"; for now the crate holds its place
//! in the workspace and its dependency on `protocol` only.
