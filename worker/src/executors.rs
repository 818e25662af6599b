//! Test executors, misbehaving on purpose: they prove the scheduler's promises.

use std::time::Duration;

use protocol::msg::Lease;

use crate::Executor;

fn param_u64(lease: &Lease, name: &str, default: u64) -> u64 {
    lease.stage.params.get(name).and_then(|v| v.as_integer()).and_then(|v| u64::try_from(v).ok()).unwrap_or(default)
}

/// Sleeps `ms` (reporting progress), then echoes its task id and inputs.
pub struct Sleep;
impl Executor for Sleep {
    fn kind(&self) -> &str {
        "sleep"
    }
    fn run(&self, lease: &Lease, inputs: &[Vec<u8>], progress: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String> {
        let ms = param_u64(lease, "ms", 100);
        let steps = (ms / 20).max(1);
        for i in 0..steps {
            std::thread::sleep(Duration::from_millis(ms / steps));
            progress((i + 1) as f64 / steps as f64, "sleeping");
        }
        Echo.run(lease, inputs, progress)
    }
}

/// Outputs one artifact: its task id and the hashes of its inputs (deterministic).
pub struct Echo;
impl Executor for Echo {
    fn kind(&self) -> &str {
        "echo"
    }
    fn run(&self, lease: &Lease, inputs: &[Vec<u8>], _: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String> {
        let mut out = format!("{}\n", lease.task).into_bytes();
        for i in inputs {
            out.extend_from_slice(protocol::ArtifactId::of(i).as_str().as_bytes());
            out.push(b'\n');
        }
        Ok(vec![out])
    }
}

/// Fails its first `n` attempts, then echoes.
pub struct FailN;
impl Executor for FailN {
    fn kind(&self) -> &str {
        "fail_n"
    }
    fn run(&self, lease: &Lease, inputs: &[Vec<u8>], progress: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String> {
        let n = param_u64(lease, "n", 1);
        if u64::from(lease.attempt) <= n {
            return Err(format!("fail_n: attempt {} of the first {n} fails on purpose", lease.attempt));
        }
        Echo.run(lease, inputs, progress)
    }
}

/// Hangs without progress (so its heartbeats stop), for `secs`, then echoes.
pub struct Hang;
impl Executor for Hang {
    fn kind(&self) -> &str {
        "hang"
    }
    fn run(&self, lease: &Lease, inputs: &[Vec<u8>], progress: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String> {
        std::thread::sleep(Duration::from_secs(param_u64(lease, "secs", 3600)));
        Echo.run(lease, inputs, progress)
    }
}

/// Kills its own process on its first `n` attempts (default every attempt).
pub struct Crash;
impl Executor for Crash {
    fn kind(&self) -> &str {
        "crash"
    }
    fn run(&self, lease: &Lease, inputs: &[Vec<u8>], progress: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String> {
        if u64::from(lease.attempt) <= param_u64(lease, "n", u64::MAX) {
            std::process::abort();
        }
        Echo.run(lease, inputs, progress)
    }
}

/// Outputs `bytes` deterministic bytes.
pub struct BigOutput;
impl Executor for BigOutput {
    fn kind(&self) -> &str {
        "big_output"
    }
    fn run(&self, lease: &Lease, _: &[Vec<u8>], progress: &dyn Fn(f64, &str)) -> Result<Vec<Vec<u8>>, String> {
        let n = param_u64(lease, "bytes", 1 << 20) as usize;
        let seed = protocol::ArtifactId::of(lease.task.to_string().as_bytes());
        let s = seed.as_str().as_bytes();
        progress(0.5, "generating");
        Ok(vec![(0..n).map(|i| s[i % s.len()] ^ (i as u8)).collect()])
    }
}

/// Every test executor.
pub fn test_executors() -> Vec<std::sync::Arc<dyn Executor>> {
    vec![
        std::sync::Arc::new(Sleep),
        std::sync::Arc::new(Echo),
        std::sync::Arc::new(FailN),
        std::sync::Arc::new(Hang),
        std::sync::Arc::new(Crash),
        std::sync::Arc::new(BigOutput),
    ]
}
