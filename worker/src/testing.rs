//! Test executors: they prove the scheduler's promises. `sleep`, `echo`, `big_output` and
//! `count` behave (the scheduler benchmark runs them); `fail_n`, `hang` and `crash`
//! misbehave on purpose, like the nodes of dora-rs's fault-tolerance tests, and exist only
//! with the `faults` feature.

use std::sync::Arc;
use std::time::Duration;

use protocol::Stage;

use crate::{ExecError, Executor, Output, TaskContext};

/// Sleeps `ms` (reporting progress), then echoes its task id and inputs.
pub struct Sleep;
impl Executor for Sleep {
    fn kind(&self) -> &str {
        "sleep"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::Sleep(p) = &ctx.stage else { return Err(ctx.not_mine("sleep")) };
        let ms = p.ms;
        let steps = (ms / 20).max(1);
        for i in 0..steps {
            std::thread::sleep(Duration::from_millis(ms / steps));
            ctx.progress((i + 1) as f64 / steps as f64, &format!("slept {} of {ms} ms", (i + 1) * (ms / steps)));
        }
        Echo.run(ctx)
    }
}

/// Outputs one artifact: its task id and the hashes of its inputs (deterministic).
pub struct Echo;
impl Executor for Echo {
    fn kind(&self) -> &str {
        "echo"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let mut out = format!("{}\n", ctx.lease.task).into_bytes();
        for i in 0..ctx.lease.inputs.len() {
            out.extend_from_slice(protocol::ArtifactId::of(&ctx.read_input(i)?).as_str().as_bytes());
            out.push(b'\n');
        }
        Ok(vec![ctx.output("echo.txt", &out)?])
    }
}

/// Fails its first `n` attempts (as bad input with `bad_input`), then echoes.
#[cfg(feature = "faults")]
pub struct FailN;
#[cfg(feature = "faults")]
impl Executor for FailN {
    fn kind(&self) -> &str {
        "fail_n"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::FailN(p) = &ctx.stage else { return Err(ctx.not_mine("fail_n")) };
        let n = p.n;
        if u64::from(ctx.lease.attempt) <= n {
            let e = format!("fail_n: attempt {} of the first {n} fails on purpose", ctx.lease.attempt);
            return Err(if p.bad_input { ExecError::BadInput(e) } else { ExecError::Failed(e) });
        }
        Echo.run(ctx)
    }
}

/// Hangs without progress (so its heartbeats stop), for `secs`, then echoes.
#[cfg(feature = "faults")]
pub struct Hang;
#[cfg(feature = "faults")]
impl Executor for Hang {
    fn kind(&self) -> &str {
        "hang"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::Hang(p) = &ctx.stage else { return Err(ctx.not_mine("hang")) };
        std::thread::sleep(Duration::from_secs(p.secs));
        Echo.run(ctx)
    }
}

/// Kills its own process on its first `n` attempts (default every attempt).
#[cfg(feature = "faults")]
pub struct Crash;
#[cfg(feature = "faults")]
impl Executor for Crash {
    fn kind(&self) -> &str {
        "crash"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::Crash(p) = &ctx.stage else { return Err(ctx.not_mine("crash")) };
        if u64::from(ctx.lease.attempt) <= p.n {
            std::process::abort();
        }
        Echo.run(ctx)
    }
}

/// Outputs `bytes` deterministic bytes.
pub struct BigOutput;
impl Executor for BigOutput {
    fn kind(&self) -> &str {
        "big_output"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::BigOutput(p) = &ctx.stage else { return Err(ctx.not_mine("big_output")) };
        for waited in (0..p.ms).step_by(20) {
            std::thread::sleep(Duration::from_millis(20.min(p.ms - waited)));
            ctx.progress(0.5 * (waited + 20).min(p.ms) as f64 / p.ms as f64, "waiting");
        }
        let n = p.bytes as usize;
        let seed = protocol::ArtifactId::of(ctx.lease.task.to_string().as_bytes());
        let s = seed.as_str().as_bytes();
        ctx.progress(0.5, "generating");
        let bytes: Vec<u8> = (0..n).map(|i| s[i % s.len()] ^ (i as u8)).collect();
        Ok(vec![ctx.output("big.bin", &bytes)?])
    }
}

/// Counts to `steps`, `ms` per step, checkpointing every `every` steps, resuming from the
/// last checkpoint of an earlier attempt: the stand-in for a training run. Its output says
/// where it resumed, so a test can see that a lost worker's work was not redone.
pub struct Count;
impl Executor for Count {
    fn kind(&self) -> &str {
        "count"
    }
    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::Count(p) = &ctx.stage else { return Err(ctx.not_mine("count")) };
        let (steps, ms, every) = (p.steps, p.ms, p.every.max(1));
        let start = match &ctx.resume {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| ExecError::storage("reading checkpoint", p, e))?;
                let step = text.trim().parse::<u64>();
                step.map_err(|_| ExecError::BadInput(format!("checkpoint {} is not a step number", p.display())))?
            }
            None => 0,
        };
        for step in start..steps {
            std::thread::sleep(Duration::from_millis(ms));
            let done = step + 1;
            ctx.progress(done as f64 / steps as f64, &format!("step {done}/{steps}"));
            if done % every == 0 && done < steps {
                let file = ctx.workdir.join("checkpoint.txt");
                std::fs::write(&file, done.to_string())
                    .map_err(|e| ExecError::storage("writing checkpoint", &file, e))?;
                ctx.checkpoint(&file)?;
            }
        }
        Ok(vec![
            ctx.output("count.txt", format!("{}\nresumed_from={start}\nsteps={steps}\n", ctx.lease.task).as_bytes())?,
        ])
    }
}

/// Every test executor this build has (the misbehaving ones with the `faults` feature).
pub fn test_executors() -> Vec<Arc<dyn Executor>> {
    let mut all: Vec<Arc<dyn Executor>> = vec![Arc::new(Sleep), Arc::new(Echo), Arc::new(BigOutput), Arc::new(Count)];
    all.extend(faults());
    all
}

#[cfg(feature = "faults")]
fn faults() -> Vec<Arc<dyn Executor>> {
    vec![Arc::new(FailN), Arc::new(Hang), Arc::new(Crash)]
}

#[cfg(not(feature = "faults"))]
fn faults() -> Vec<Arc<dyn Executor>> {
    Vec::new()
}
