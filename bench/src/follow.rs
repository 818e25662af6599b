//! The follow benchmark: loss curves of the policy variants on synthetic demos whose target
//! only the video shows, against the loss of a policy that ignores its inputs, compared by
//! training seed (`g2a bench follow`).

use std::time::Instant;

use serde::{Deserialize, Serialize};

use trainer::TrainError;
use trainer::config::TrainerConfig;
use trainer::synthetic::Targets;
use trainer::train::{TrainRun, train};

/// One variant's run of the follow benchmark.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FollowRun {
    /// The policy variant.
    pub variant: String,
    /// Its training seed (initialisation and batch order).
    pub seed: u64,
    /// Wall seconds of its training.
    pub seconds: f64,
    /// Mean behaviour-cloning loss over the last tenth of steps of each eighth of the run
    /// (so `loss[7]` is the end of training).
    pub loss: Vec<f64>,
    /// The median over the same steps of the norm of all gradients together, before clipping
    /// (empty in runs made before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub grad_norm: Vec<f64>,
}

/// How far below the [`input_free_loss`] a run's loss must be to count as off the plateau.
pub const PLATEAU_DROP: f64 = 0.1;

impl FollowRun {
    /// The first mark (an index into `loss`) at which the loss is more than
    /// [`PLATEAU_DROP`] below `plateau`; `None` when the run never left the plateau.
    pub fn left_plateau_at(&self, plateau: f64) -> Option<usize> {
        self.loss.iter().position(|&l| l < (1.0 - PLATEAU_DROP) * plateau)
    }

    /// Whether the run ends more than [`PLATEAU_DROP`] below `plateau`.
    pub fn ends_off_plateau(&self, plateau: f64) -> bool {
        self.loss.last().is_some_and(|&l| l < (1.0 - PLATEAU_DROP) * plateau)
    }
}

/// The behaviour-cloning loss of a policy that ignores what it is shown, the best such a
/// policy can do: the entropy (in nats) of each action dimension's bins, averaged over the
/// dimensions as the loss averages them, plus the gripper's and the terminate flag's, each
/// step weighted as batches draw it (a demo uniformly, then one of its steps). A loss that
/// stays here has learnt nothing from its inputs: the plateau of the follow benchmark.
pub fn input_free_loss(set: &trainer::TrainSet) -> f64 {
    // Ordered maps: the sums run in bin order, so the same demos give the same bits (a hash
    // map's order, and so the last bits of its sums, changes from one map to the next).
    fn entropy(counts: &std::collections::BTreeMap<u32, f64>) -> f64 {
        let total: f64 = counts.values().sum();
        counts.values().filter(|&&c| c > 0.0).map(|&c| -(c / total) * (c / total).ln()).sum()
    }
    let dims = set.action_space.dims.len();
    let mut actions = vec![std::collections::BTreeMap::<u32, f64>::new(); dims];
    let (mut gripper, mut terminate) = (std::collections::BTreeMap::new(), std::collections::BTreeMap::new());
    for d in set.demos.iter().filter(|d| !d.actions.is_empty()) {
        let w = 1.0 / d.actions.len() as f64;
        for (t, row) in d.actions.iter().enumerate() {
            for (k, &bin) in row.iter().enumerate().take(dims) {
                *actions[k].entry(bin).or_default() += w;
            }
            *gripper.entry(u32::from(d.gripper[t])).or_default() += w;
            *terminate.entry(u32::from(d.terminate[t])).or_default() += w;
        }
    }
    let per_dim = actions.iter().map(entropy).sum::<f64>() / dims.max(1) as f64;
    per_dim + entropy(&gripper) + entropy(&terminate)
}

/// Two variants compared over the training seeds both were run with: the seeds on which only
/// `a`'s run ended off the plateau and those on which only `b`'s did (the discordant pairs of
/// McNemar's test), and how many seeds `a`'s final loss was below `b`'s.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FollowPair {
    /// The first variant.
    pub a: String,
    /// The second variant.
    pub b: String,
    /// Seeds both were run with.
    pub seeds: usize,
    /// Seeds on which only `a` ended off the plateau.
    pub only_a: usize,
    /// Seeds on which only `b` ended off the plateau.
    pub only_b: usize,
    /// Seeds on which `a`'s final loss was below `b`'s.
    pub a_lower: usize,
}

impl FollowBench {
    /// Joins benchmarks run apart (other seeds, other hosts) into one: they must have the
    /// same steps, demos and configuration but for the training seed, and no variant and
    /// seed twice. `origins` name the parts in errors.
    pub fn merge(parts: Vec<(String, FollowBench)>) -> Result<FollowBench, String> {
        let mut parts = parts.into_iter();
        let Some((first_origin, mut out)) = parts.next() else { return Err("there is nothing to merge".into()) };
        let seedless = |c: &TrainerConfig| {
            let mut c = c.clone();
            c.train.seed = 0;
            c
        };
        for (origin, b) in parts {
            if (b.steps, b.demos, b.targets) != (out.steps, out.demos, out.targets)
                || seedless(&b.config) != seedless(&out.config)
            {
                return Err(format!(
                    "{origin} was run with {} steps on {} demos ({:?} targets), {first_origin} with {} on {} ({:?}), or with another configuration; merge runs of one setting",
                    b.steps, b.demos, b.targets, out.steps, out.demos, out.targets
                ));
            }
            for r in b.runs {
                if out.runs.iter().any(|o| o.variant == r.variant && o.seed == r.seed) {
                    return Err(format!("{origin} has {} at seed {} again; each run may come once", r.variant, r.seed));
                }
                out.runs.push(r);
            }
        }
        out.input_free_loss = input_free_loss(&follow_set(out.demos, &out.config, out.targets));
        Ok(out)
    }

    /// Every pair of variants (in the order asked) over their shared seeds.
    pub fn pairs(&self) -> Vec<FollowPair> {
        let mut variants: Vec<&str> = Vec::new();
        for r in &self.runs {
            if !variants.contains(&r.variant.as_str()) {
                variants.push(&r.variant);
            }
        }
        let mut out = Vec::new();
        for (i, a) in variants.iter().enumerate() {
            for b in &variants[i + 1..] {
                let mut p =
                    FollowPair { a: a.to_string(), b: b.to_string(), seeds: 0, only_a: 0, only_b: 0, a_lower: 0 };
                for ra in self.runs.iter().filter(|r| r.variant == *a) {
                    let Some(rb) = self.runs.iter().find(|r| r.variant == *b && r.seed == ra.seed) else { continue };
                    p.seeds += 1;
                    match (ra.ends_off_plateau(self.input_free_loss), rb.ends_off_plateau(self.input_free_loss)) {
                        (true, false) => p.only_a += 1,
                        (false, true) => p.only_b += 1,
                        _ => {}
                    }
                    if ra.loss.last() < rb.loss.last() {
                        p.a_lower += 1;
                    }
                }
                out.push(p);
            }
        }
        out
    }
}

/// What the follow benchmark measured: each variant's loss curve on the same data.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FollowBench {
    /// Training steps per variant.
    pub steps: u64,
    /// Demos in the data.
    pub demos: usize,
    /// Where their targets lie (files from before the choice existed: the corners).
    #[serde(default)]
    pub targets: Targets,
    /// The model and training configuration used (a small one; see [`follow_config`]).
    pub config: TrainerConfig,
    /// The loss of a policy that ignores its inputs on these demos ([`input_free_loss`]).
    /// Computed again from the demos when runs are merged, so that files without it merge.
    #[serde(default)]
    pub input_free_loss: f64,
    /// One run per variant and training seed, in the order asked.
    pub runs: Vec<FollowRun>,
}

/// The configuration of the follow benchmark: `tiny`'s shape at 32 x 32 pixels in 8 x 8
/// patches, one layer a module and 32-wide tokens (a run of 6,000 steps takes minutes on
/// one core), batch 8 at a learning rate of 1e-3, no translation, so that the video's hand
/// and the robot's frames stay in register.
pub fn follow_config(steps: u64) -> Result<TrainerConfig, TrainError> {
    let mut c = TrainerConfig::named_or_file("tiny")?;
    c.name = "follow".into();
    let m = &mut c.model;
    (m.image, m.patch, m.width, m.latents) = (32, 8, 32, 8);
    (m.video_frames, m.history, m.chunk, m.track_points) = (6, 3, 1, 1);
    (m.vit_layers, m.policy_layers, m.track_layers) = (1, 1, 1);
    let t = &mut c.train;
    (t.steps, t.checkpoint_every, t.batch, t.warmup, t.lr) = (steps, steps, 8, 20, 1e-3);
    (t.augment_shift, t.prefetch) = (0, 2);
    Ok(c)
}

/// The follow benchmark's demos: `demos` of [`trainer::synthetic::follow_demos_with`] at the
/// configuration's image size, 8 steps each, from one fixed seed, their targets as `targets`.
fn follow_set(demos: usize, config: &TrainerConfig, targets: Targets) -> trainer::TrainSet {
    trainer::synthetic::follow_demos_with(demos, config.model.image, 8, 7, targets)
}

/// Trains each of `variants` with `config` (usually [`follow_config`]) and each training seed
/// of `seeds` on [`follow_set`] (`demos` reaching demos whose target only the video shows
/// before the first step) and reports their loss curves. Each step moves the gripper 40% of the way, so from the second step on
/// two of its positions say where the target is: `rt1`, which never sees the target, can
/// learn it from the robot's own frames, and a variant that also reads where the video's
/// hand goes can end below it. When a run leaves the loss's first plateau depends on its
/// seed, so compare variants over several.
pub fn follow(
    config: &TrainerConfig,
    variants: &[String],
    seeds: &[u64],
    demos: usize,
    targets: Targets,
    dir: &std::path::Path,
) -> Result<FollowBench, TrainError> {
    let mut config = config.clone();
    let steps = config.train.steps;
    let set = follow_set(demos, &config, targets);
    let mut runs = Vec::with_capacity(variants.len() * seeds.len());
    for (variant, &seed) in variants.iter().flat_map(|v| seeds.iter().map(move |s| (v, s))) {
        config.train.seed = seed;
        let out = dir.join(format!("{variant}-{seed}"));
        let t = Instant::now();
        let summary = train(
            &TrainRun { config: &config, variant, mixture: &[], set: &set, out_dir: &out, resume: None, threads: 1 },
            &mut trainer::Quiet,
        )?;
        let seconds = t.elapsed().as_secs_f64();
        let h = &summary.history;
        let n = h.len();
        let window = (n / 10).max(1);
        // The steps of each mark: the last tenth of the run's steps before each eighth's end.
        let marks: Vec<&[trainer::LossPoint]> = (1..=8)
            .map(|k| {
                let end = (k * n / 8).max(1);
                &h[end.saturating_sub(window)..end]
            })
            .collect();
        let loss = marks.iter().map(|w| w.iter().map(|p| f64::from(p.bc)).sum::<f64>() / w.len() as f64).collect();
        let grad_norm = marks
            .iter()
            .map(|w| {
                let mut g: Vec<f64> = w.iter().filter_map(|p| p.grad_norm).map(f64::from).collect();
                g.sort_by(f64::total_cmp);
                g.get(g.len() / 2).copied()
            })
            .collect::<Option<Vec<f64>>>()
            .unwrap_or_default();
        runs.push(FollowRun { variant: variant.clone(), seed, seconds, loss, grad_norm });
    }
    Ok(FollowBench { steps, demos, targets, config, input_free_loss: input_free_loss(&set), runs })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(variant: &str, seed: u64, end: f64) -> FollowRun {
        let mut loss = vec![5.5; 8];
        loss[7] = end;
        FollowRun { variant: variant.into(), seed, seconds: 1.0, loss, grad_norm: Vec::new() }
    }

    #[test]
    fn merged_benchmarks_keep_every_run_and_refuse_mismatches() {
        let part = |runs| FollowBench {
            steps: 80,
            demos: 8,
            targets: Targets::Corners,
            config: follow_config(80).expect("config"),
            input_free_loss: 0.0,
            runs,
        };
        let a = part(vec![run("a", 0, 3.0), run("b", 0, 5.5)]);
        let b = part(vec![run("a", 1, 3.0)]);
        let m = FollowBench::merge(vec![("a.json".into(), a.clone()), ("b.json".into(), b.clone())]).expect("merge");
        assert_eq!(m.runs.len(), 3);
        let expected = input_free_loss(&follow_set(8, &m.config, Targets::Corners));
        assert!(m.input_free_loss > 1.0 && m.input_free_loss == expected, "{}", m.input_free_loss);
        let again = FollowBench::merge(vec![("a.json".into(), a.clone()), ("a2.json".into(), a.clone())]);
        assert!(again.expect_err("twice").contains("a2.json has a at seed 0 again"));
        let mut other = b.clone();
        other.config.train.lr = 1e-4;
        let err = FollowBench::merge(vec![("a.json".into(), a), ("c.json".into(), other)]).expect_err("config");
        assert!(err.contains("c.json") && err.contains("another configuration"), "{err}");
        let mut spread = b.clone();
        spread.targets = Targets::Anywhere;
        let err = FollowBench::merge(vec![("b.json".into(), b), ("d.json".into(), spread)]).expect_err("targets");
        assert!(err.contains("d.json") && err.contains("Anywhere"), "{err}");
        assert!(FollowBench::merge(Vec::new()).is_err());
    }

    #[test]
    fn the_input_free_loss_is_the_entropy_of_the_targets() {
        let mut set = trainer::synthetic::follow_demos(4, 32, 8, 1);
        let dims = set.action_space.dims.len();
        for (i, d) in set.demos.iter_mut().enumerate() {
            let steps = d.actions.len();
            assert_eq!(steps, 8);
            for row in &mut d.actions {
                row.iter_mut().for_each(|b| *b = 3);
                row[0] = if i % 2 == 0 { 3 } else { 5 };
            }
            d.gripper = vec![false; steps];
            d.terminate = (0..steps).map(|t| t + 1 == steps).collect();
        }
        let h_terminate = -(0.125f64 * 0.125f64.ln() + 0.875 * 0.875f64.ln());
        let expected = 2f64.ln() / dims as f64 + h_terminate;
        assert!((input_free_loss(&set) - expected).abs() < 1e-12, "{} against {expected}", input_free_loss(&set));
    }

    #[test]
    fn pairs_count_the_seeds_only_one_side_left_the_plateau_on() {
        let mut back = run("a", 3, 5.5);
        back.loss[4] = 3.0;
        assert_eq!((back.left_plateau_at(5.6), back.ends_off_plateau(5.6)), (Some(4), false));
        assert_eq!(run("a", 0, 5.5).left_plateau_at(5.6), None);
        let b = FollowBench {
            steps: 80,
            demos: 8,
            targets: Targets::Corners,
            config: follow_config(80).expect("config"),
            input_free_loss: 5.6,
            runs: vec![
                run("a", 0, 3.0),
                run("a", 1, 3.0),
                run("a", 2, 5.5),
                back,
                run("b", 0, 5.5),
                run("b", 1, 2.0),
                run("b", 2, 4.0),
                run("c", 0, 5.5),
                run("c", 9, 2.0),
            ],
        };
        let p = b.pairs();
        let ab = FollowPair { a: "a".into(), b: "b".into(), seeds: 3, only_a: 1, only_b: 1, a_lower: 1 };
        let ac = FollowPair { a: "a".into(), b: "c".into(), seeds: 1, only_a: 1, only_b: 0, a_lower: 1 };
        let bc = FollowPair { a: "b".into(), b: "c".into(), seeds: 1, only_a: 0, only_b: 0, a_lower: 0 };
        assert_eq!(p, vec![ab, ac, bc]);
    }
}
