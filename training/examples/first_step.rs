//! Can a policy fit its demos' first actions at all? Trains a variant on the dataset's demos cut
//! to their first step (the first frame, the first action, and the frame after it), then
//! counts the distinct first actions it gives the demos and their mean |error| against the
//! average demo's, per task.
//!
//! cargo run --release -p training --example first_step -- DATASET VARIANT STEPS OUT
//!
//! (`tiny` at batch 8 on one thread; the dataset's `train` split. Read the policy on held-out
//! demos with the `fit` example.)

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sim_workers::datagen::{Manifest, PairRecord};
use trainer::{EnvCondition, Image, Policy, Quiet, TrainRun, TrainerConfig, train};

type Fail = Box<dyn std::error::Error>;

/// A demo's first action as the policy gave it, and as the demo has it.
type Pair = (Vec<f64>, Vec<f64>);

fn main() -> Result<(), Fail> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [dir, variant, steps, out] = &args[..] else {
        return Err("usage: first_step DATASET VARIANT STEPS OUT".into());
    };
    let dir = Path::new(dir);
    let mut config = TrainerConfig::named_or_file("tiny")?;
    config.train.steps = steps.parse()?;
    let suite = sim_workers::suite::Suite::builtin()?;
    let manifest = Manifest::read(dir)?;
    let splits = vec!["train".to_string()];
    let files = |rec: &PairRecord| -> Result<(PathBuf, PathBuf), worker::ExecError> {
        Ok((dir.join("episodes").join(&rec.episode), dir.join("pairs").join(&rec.pair)))
    };
    let mut set = training::load_set(&suite, &manifest, &splits, config.model.image, dir.display().to_string(), &files)
        .map_err(|e| format!("{e}"))?;
    for d in &mut set.demos {
        d.frames.truncate(2);
        d.actions.truncate(1);
        d.gripper.truncate(1);
        d.terminate.truncate(1);
        let keep = 2 * d.tau_r.points;
        d.tau_r.frames = 2;
        d.tau_r.xy.truncate(keep);
        d.tau_r.visible.truncate(keep);
        if !d.tau_r.query_frames.is_empty() {
            d.tau_r.query_frames.iter_mut().for_each(|f| *f = (*f).min(1));
        }
    }
    let out = Path::new(out);
    let run = TrainRun { config: &config, variant, mixture: &[], set: &set, out_dir: out, resume: None, threads: 1 };
    let summary = train(&run, &mut Quiet)?;
    let policy = Policy::load(&summary.checkpoint)?;
    let space = &set.action_space;
    let task = |s: &str| s.split_whitespace().next().unwrap_or("").to_string();
    let conds: Vec<EnvCondition> =
        set.demos.iter().map(|d| policy.condition(&d.video, &d.instruction)).collect::<Result<_, _>>()?;
    let envs: Vec<(&[Image], &EnvCondition)> = set.demos.iter().zip(&conds).map(|(d, c)| (&d.frames[..1], c)).collect();
    let acts = policy.act(&envs)?;
    let mut by_task: BTreeMap<String, Vec<Pair>> = BTreeMap::new();
    for (d, a) in set.demos.iter().zip(&acts) {
        by_task.entry(task(&d.instruction)).or_default().push((a[0].delta.clone(), space.decode(&d.actions[0])?));
    }
    let tail: Vec<f32> = summary.history.iter().rev().take(100).map(|p| p.bc).collect();
    let bc = tail.iter().sum::<f32>() / tail.len().max(1) as f32;
    println!("{variant}, {steps} steps on first steps only, bc over the last 100 steps {bc:.3}");
    for (t, rows) in &by_task {
        let n = rows.len() as f64;
        let dims = rows[0].1.len();
        let mean: Vec<f64> = (0..dims).map(|k| rows.iter().map(|r| r.1[k]).sum::<f64>() / n).collect();
        let err = |f: &dyn Fn(&Pair, usize) -> f64| -> String {
            (0..dims).map(|k| format!("{:6.1}", 1000.0 * rows.iter().map(|r| f(r, k)).sum::<f64>() / n)).collect()
        };
        let distinct: Vec<usize> = (0..dims)
            .map(|k| rows.iter().map(|r| r.0[k].to_bits()).collect::<std::collections::BTreeSet<_>>().len())
            .collect();
        println!(
            "  {t:6} {} demos, distinct {distinct:?}: policy |err| [{}]  average demo [{}]",
            rows.len(),
            err(&|r, k| (r.0[k] - r.1[k]).abs()),
            err(&|r, k| (mean[k] - r.1[k]).abs())
        );
    }
    Ok(())
}
