//! Shared helpers for the simulator's integration tests.
#![allow(dead_code)]

use sim_workers::{Env, RenderQuality, Renderer, SceneSpec, Split, Suite};

/// The built-in suite.
pub fn suite() -> Suite {
    Suite::builtin().expect("the built-in suite parses")
}

/// The first split or level a task belongs to.
pub fn split_of(suite: &Suite, task: &str) -> Split {
    suite.memberships(task).into_iter().next().expect("every task belongs to a split")
}

/// An environment for one episode, arm stowed.
pub fn env(suite: &Suite, task: &str, split: Split, seed: u64) -> Env {
    Env::new(suite, SceneSpec::sample(suite, task, split, seed).expect("scene")).expect("env")
}

/// A square renderer for `env`.
pub fn renderer(env: &Env, size: u32) -> Renderer {
    Renderer::new(env.model(), "front", size, size, RenderQuality::default()).expect("renderer")
}

/// Keeps a copy of a file a test wrote as a seed of fuzz target `target`, when
/// `G2A_FUZZ_SEEDS` names the corpus folder (`make fuzz-seeds` sets it).
pub fn keep_seed(target: &str, name: &str, bytes: &[u8]) {
    if let Some(dir) = std::env::var_os("G2A_FUZZ_SEEDS") {
        let dir = std::path::Path::new(&dir).join(target);
        std::fs::create_dir_all(&dir).expect("seed folder");
        std::fs::write(dir.join(name), bytes).expect("seed");
    }
}
