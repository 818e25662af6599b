//! Can a policy fit its demos' first actions at all? Trains a variant (`tiny`, batch 8, one
//! thread) on a dataset's demos cut to their first step: the first frame, the first action,
//! and the frame after it. Read the checkpoint it prints with the `fit` example, on the
//! uncut dataset and on held-out demos:
//!
//! ```text
//! cargo run --release -p training --example first_step -- DATASET VARIANT STEPS OUT
//! cargo run --release -p training --example fit -- OUT/checkpoint-0000STEPS.g2ackpt DATASET HELD
//! ```

use std::path::Path;

use trainer::{Quiet, TrainRun, TrainerConfig, train};

type Fail = Box<dyn std::error::Error>;

fn main() -> Result<(), Fail> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [dir, variant, steps, out] = &args[..] else {
        return Err("usage: first_step DATASET VARIANT STEPS OUT".into());
    };
    let mut config = TrainerConfig::named_or_file("tiny")?;
    config.train.steps = steps.parse()?;
    let suite = sim_workers::suite::Suite::builtin()?;
    let mut set =
        training::load_folder(&suite, Path::new(dir), config.model.image).map_err(|e| format!("dataset {dir}: {e}"))?;
    for d in &mut set.demos {
        d.frames.truncate(2);
        d.actions.truncate(1);
        d.gripper.truncate(1);
        d.terminate.truncate(1);
        let keep = 2 * d.tau_r.points;
        d.tau_r.frames = 2;
        d.tau_r.xy.truncate(keep);
        d.tau_r.visible.truncate(keep);
        d.tau_r.query_frames.iter_mut().for_each(|f| *f = (*f).min(1));
    }
    let run = TrainRun {
        config: &config,
        variant,
        mixture: &[],
        set: &set,
        out_dir: Path::new(out),
        resume: None,
        threads: 1,
    };
    let summary = train(&run, &mut Quiet)?;
    let tail: Vec<f32> = summary.history.iter().rev().take(100).map(|p| p.bc).collect();
    let bc = tail.iter().sum::<f32>() / tail.len().max(1) as f32;
    println!(
        "{variant}, {steps} steps on first steps only, bc over the last 100 steps {bc:.3}: {}",
        summary.checkpoint.display()
    );
    Ok(())
}
