//! How well a trained policy's actions match demos, teacher-forced: at each step of each demo
//! the policy gets the demo's own frames so far and its conditioning (the demo's video,
//! goal image or instruction), and its action is compared with the demo's. The yardstick is
//! the average demo: the mean action of the first dataset's demos of the same task at the
//! same step, which knows nothing of the scene. A policy no closer than it at a step does not
//! use what the frames show there. The first dataset should be the one the policy was
//! trained on; the others held-out demos of the same tasks (other seeds).
//!
//! ```text
//! g2a datagen --tasks push_block,pick_block --episodes 48 --size 64 --frames 16 --queries 32 --out TRAIN
//! g2a datagen --tasks push_block,pick_block --seeds 5000..5024 --size 64 --frames 16 --queries 32 --out HELD
//! g2a train --data TRAIN --variant rt1 --steps 2500 --out RUN
//! cargo run --release -p training --example fit -- RUN/checkpoint-00002500.g2ackpt TRAIN HELD [--mean]
//! ```
//!
//! Prints, per dataset, how many distinct values each dimension of the policy's first action
//! takes over the demos, and per task (the instruction's first word) and step (0, 1, 2, and 3 on),
//! the mean absolute error of each action dimension in thousandths of its unit (mm for
//! metres, mrad for radians), the policy's and the average demo's. `--mean` decodes the
//! policy's actions as the probability-weighted mean of the bins instead of the most likely
//! bin.

use std::collections::BTreeMap;
use std::path::Path;

use trainer::{Decode, EnvCondition, Image, Policy, TrainSet};

type Fail = Box<dyn std::error::Error>;

fn load(dir: &Path, size: usize) -> Result<TrainSet, Fail> {
    let suite = sim_workers::suite::Suite::builtin()?;
    training::load_folder(&suite, dir, size).map_err(|e| format!("dataset {}: {e}", dir.display()).into())
}

/// The task a demo belongs to, for grouping: its instruction's first word.
fn task(instruction: &str) -> String {
    instruction.split_whitespace().next().unwrap_or("").to_string()
}

/// The step bucket a row reports: 0, 1, 2, then 3 for all later steps.
fn bucket(t: usize) -> usize {
    t.min(3)
}

/// Absolute-error sums per dimension, the policy's and the average demo's, and their count.
#[derive(Default)]
struct Errors {
    policy: Vec<f64>,
    average: Vec<f64>,
    n: usize,
}

impl Errors {
    fn add(&mut self, got: &[f64], average: &[f64], want: &[f64]) {
        if self.n == 0 {
            (self.policy, self.average) = (vec![0.0; want.len()], vec![0.0; want.len()]);
        }
        for (k, w) in want.iter().enumerate() {
            self.policy[k] += (got[k] - w).abs();
            self.average[k] += (average[k] - w).abs();
        }
        self.n += 1;
    }

    fn show(sums: &[f64], n: usize) -> String {
        sums.iter().map(|s| format!("{:6.1}", 1000.0 * s / n as f64)).collect::<Vec<_>>().join(" ")
    }
}

fn main() -> Result<(), Fail> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let decode = match args.iter().position(|a| a == "--mean") {
        Some(i) => {
            args.remove(i);
            Decode::Mean
        }
        None => Decode::Mode,
    };
    if args.len() < 2 {
        return Err("usage: fit CHECKPOINT TRAIN_DATASET [HELD_OUT_DATASET ...] [--mean]".into());
    }
    let policy = Policy::load(Path::new(&args[0])).map_err(|e| format!("checkpoint {}: {e}", args[0]))?;
    let size = policy.meta().config.model.image;
    let reference = load(Path::new(&args[1]), size)?;
    let space = reference.action_space.clone();
    let decoded = |tokens: &[u32]| space.decode(tokens).map_err(|e| format!("a demo's action: {e}"));
    let mut sums: BTreeMap<(String, usize), (Vec<f64>, usize)> = BTreeMap::new();
    for d in &reference.demos {
        for (t, a) in d.actions.iter().enumerate() {
            let v = decoded(a)?;
            let e = sums.entry((task(&d.instruction), t)).or_insert_with(|| (vec![0.0; v.len()], 0));
            e.0.iter_mut().zip(&v).for_each(|(s, x)| *s += x);
            e.1 += 1;
        }
    }
    let average: BTreeMap<(String, usize), Vec<f64>> =
        sums.into_iter().map(|(k, (s, n))| (k, s.into_iter().map(|x| x / n as f64).collect())).collect();
    let dims: Vec<&str> = space.dims.iter().map(|d| d.name.as_str()).collect();
    println!(
        "{} ({}), decoded as the {}; mean |error| per dimension [{}], thousandths of a unit",
        args[0],
        policy.meta().variant_name,
        if decode == Decode::Mean { "bins' mean" } else { "most likely bin" },
        dims.join(" ")
    );
    for dir in &args[1..] {
        let set = if dir == &args[1] { reference.clone() } else { load(Path::new(dir), size)? };
        let conds: Vec<EnvCondition> =
            set.demos.iter().map(|d| policy.condition(&d.video, &d.instruction)).collect::<Result<_, _>>()?;
        let longest = set.demos.iter().map(|d| d.actions.len()).max().unwrap_or(0);
        let mut rows: BTreeMap<(String, usize), Errors> = BTreeMap::new();
        // Each dimension's distinct first actions over the demos (bins' centres, so exact).
        let mut first: Vec<std::collections::BTreeSet<u64>> = Vec::new();
        for t in 0..longest {
            let live: Vec<usize> = (0..set.demos.len()).filter(|&i| set.demos[i].actions.len() > t).collect();
            let envs: Vec<(&[Image], &EnvCondition)> =
                live.iter().map(|&i| (&set.demos[i].frames[..=t], &conds[i])).collect();
            let acts = policy.act_decoded(&envs, decode)?;
            for (&i, chunk) in live.iter().zip(&acts) {
                let d = &set.demos[i];
                let want = decoded(&d.actions[t])?;
                let key = task(&d.instruction);
                let zero = vec![0.0; want.len()];
                let avg = average.get(&(key.clone(), t)).unwrap_or(&zero);
                rows.entry((key, bucket(t))).or_default().add(&chunk[0].delta, avg, &want);
                if t == 0 {
                    first.resize_with(want.len(), Default::default);
                    first.iter_mut().zip(&chunk[0].delta).for_each(|(seen, v)| {
                        seen.insert(v.to_bits());
                    });
                }
            }
        }
        let distinct: Vec<String> = first.iter().map(|f| f.len().to_string()).collect();
        println!(
            "{dir}: {} demos; the policy's first actions take [{}] distinct values per dimension",
            set.demos.len(),
            distinct.join(" ")
        );
        println!("  {:8} {:5} {:>5}  {:<27}  average demo", "task", "step", "n", "policy");
        for ((key, b), e) in &rows {
            let step = if *b < 3 { b.to_string() } else { "3+".into() };
            println!(
                "  {key:8} {step:5} {:5}  {}  {}",
                e.n,
                Errors::show(&e.policy, e.n),
                Errors::show(&e.average, e.n)
            );
        }
    }
    Ok(())
}
