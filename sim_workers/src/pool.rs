//! Runs jobs on a few named threads, each with its own state (a renderer, say, which must
//! stay on its thread), stopping at the first error.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::error::SimError;

/// Runs `work` over `jobs` on up to `threads` threads named `<name>-N`. Each thread makes
/// its state with `init` and keeps it for all its jobs. `done` sees each result as it comes.
/// Results come back in job order; the first error stops the others and is returned.
pub(crate) fn run_jobs<J: Sync, S, T: Send>(
    jobs: &[J],
    threads: usize,
    name: &str,
    init: &(dyn Fn() -> S + Sync),
    work: &(dyn Fn(&mut S, &J) -> Result<T, SimError> + Sync),
    done: &(dyn Fn(&T) + Sync),
) -> Result<Vec<T>, SimError> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<T>>> = Mutex::new((0..jobs.len()).map(|_| None).collect());
    let failure: Mutex<Option<SimError>> = Mutex::new(None);
    let failed = || failure.lock().map(|f| f.is_some()).unwrap_or(true);
    let fail = |e: SimError| {
        if let Ok(mut f) = failure.lock() {
            f.get_or_insert(e);
        }
    };
    std::thread::scope(|s| {
        for n in 0..threads.clamp(1, jobs.len().max(1)) {
            let body = || {
                let mut state = init();
                while !failed() {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(job) = jobs.get(i) else { return };
                    match work(&mut state, job) {
                        Ok(t) => {
                            done(&t);
                            if let Ok(mut r) = results.lock() {
                                r[i] = Some(t);
                            }
                        }
                        Err(e) => return fail(e),
                    }
                }
            };
            if let Err(e) = std::thread::Builder::new().name(format!("{name}-{n}")).spawn_scoped(s, body) {
                fail(SimError::Render(format!("could not start a {name} thread: {e}")));
            }
        }
    });
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    Ok(results.into_inner().unwrap_or_default().into_iter().flatten().collect())
}
