//! The evaluation report: the paper's tables from the `eval` tasks' records.
//!
//! - Table 1 form: rows are policies (RT1, RT1-GC, the real-human-video baseline, Gen2Act
//!   without tracks, Gen2Act, then any other), columns MG, G, OTG, MTG and their average;
//!   each cell is successes/episodes with a 95% Wilson interval.
//! - Table 3 form: the Gen2Act policies with co-training (a teleop component in their
//!   mixture) and without, and every other variant evaluated both ways.
//! - Failure analysis: per level, the Gen2Act policies' failures with plausible and with
//!   implausible generated videos.
//! - Table 2 form, for `chain` stages: per activity and policy, the share of episodes that
//!   got through each step (success up to that stage).
//! - Table 1 pooled over training runs (policies trained alike but for their seed), and
//!   paired comparisons of Gen2Act against every other policy on the episodes both ran,
//!   with McNemar's exact test (`paired`).
//! - Reaching (`reach`): per recipe and level, the episodes whose gripper came within
//!   [`REACH_CM`] of the point where the task's motion starts, and the median closest
//!   approach; and the paired comparisons again with reaching as the outcome.
//! - Episode previews: links to the animated previews the eval and chain tasks made.
//! - Provenance: for every policy its checkpoint, configuration, steps, dataset and mixture,
//!   and the video generator.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

#[cfg(test)]
use protocol::records::ChainShard;
use protocol::records::PolicyInfo;

mod collect;
mod paired;
mod reach;

pub use collect::{CollectError, Collected, Store, collect};
pub use paired::{PairedCell, PairedRow, PooledRow, Recipe, RunPairing, RunSigns, holm, mcnemar_exact};
pub use reach::{REACH_CM, ReachCell, ReachRow, ReachTaskRow};

/// Levels in the paper's column order.
pub const LEVELS: [&str; 4] = ["MG", "G", "OTG", "MTG"];

/// The 95% Wilson score interval of `successes` out of `n`.
pub fn wilson(successes: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Successes of some episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Successes.
    pub successes: u64,
    /// Episodes.
    pub episodes: u64,
    /// Success rate.
    pub rate: f64,
    /// 95% Wilson interval, low end.
    pub low: f64,
    /// High end.
    pub high: f64,
}

impl Cell {
    fn new(successes: u64, episodes: u64) -> Self {
        let (low, high) = wilson(successes, episodes);
        let rate = if episodes == 0 { 0.0 } else { successes as f64 / episodes as f64 };
        Cell { successes, episodes, rate, low, high }
    }

    /// The mean of the rates of `levels` that have episodes, with their pooled counts.
    fn average(levels: &[Cell]) -> Self {
        let with: Vec<&Cell> = levels.iter().filter(|c| c.episodes > 0).collect();
        let (s, n) = with.iter().fold((0, 0), |(s, n), c| (s + c.successes, n + c.episodes));
        let mut average = Cell::new(s, n);
        if !with.is_empty() {
            average.rate = with.iter().map(|c| c.rate).sum::<f64>() / with.len() as f64;
        }
        average
    }

    fn text(&self) -> String {
        if self.episodes == 0 {
            return "-".into();
        }
        format!(
            "{}/{} ({:.0}% [{:.0}, {:.0}])",
            self.successes,
            self.episodes,
            100.0 * self.rate,
            100.0 * self.low,
            100.0 * self.high
        )
    }
}

mod build;
mod markdown;

pub use markdown::RowText;

/// One row of Table 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// The policy's stage.
    pub policy: String,
    /// Its variant.
    pub variant: String,
    /// Whether its mixture has a teleop component.
    pub cotrained: bool,
    /// Cells by level, in [`LEVELS`] order.
    pub levels: Vec<Cell>,
    /// Mean of the level success rates (levels with episodes), and the pooled counts.
    pub average: Cell,
}

/// Successes on one task of one level, per policy: where Table 1's cells come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskRow {
    /// Level.
    pub level: String,
    /// Task.
    pub task: String,
    /// One cell per policy, in the order of [`Report::policies`].
    pub cells: Vec<Cell>,
    /// How the episodes ended (`success`, `terminated`, `step_limit`...) with their counts,
    /// per policy in the same order.
    pub ends: Vec<BTreeMap<String, u64>>,
    /// Per policy in the same order, how many distinct action sequences its episodes with an
    /// action digest took, and how many such episodes it has: every episode is a scene of its
    /// own, so a policy that acts on what it sees takes about one sequence an episode, and one
    /// that replays a few trajectories whatever the scene holds takes far fewer. Empty in
    /// reports made before it.
    #[serde(default)]
    pub distinct: Vec<(u64, u64)>,
}

/// One policy's failures at one level, by what went wrong: the generated video was
/// implausible, or it was plausible and the robot never got hold of the task's object (a failed
/// grasp), or got hold of it and still failed (a failure after the grasp).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FailureRow {
    /// The policy (empty in reports made before the analysis was per policy: the Gen2Act
    /// policies together).
    #[serde(default)]
    pub policy: String,
    /// Its variant.
    #[serde(default)]
    pub variant: String,
    /// Level.
    pub level: String,
    /// Episodes.
    pub episodes: u64,
    /// Failures.
    pub failures: u64,
    /// Failures whose generated video was plausible.
    pub failures_plausible: u64,
    /// Failures whose generated video was implausible (never for RT1, which does not see it).
    pub failures_implausible: u64,
    /// Successes despite an implausible video.
    pub successes_implausible: u64,
    /// Failures with a plausible video in which the robot never got hold of the task's
    /// object or fixture.
    #[serde(default)]
    pub failed_grasp: u64,
    /// Failures with a plausible video after the robot got hold of it. With `failed_grasp`
    /// it sums to `failures_plausible` less the failures of tasks that move nothing.
    #[serde(default)]
    pub failed_after_grasp: u64,
}

impl FailureRow {
    /// The share of its episodes' generated videos that were implausible.
    pub fn implausible_share(&self) -> f64 {
        if self.episodes == 0 {
            0.0
        } else {
            (self.failures_implausible + self.successes_implausible) as f64 / self.episodes as f64
        }
    }
}

/// Whether an OTG or MTG task's instructions use only words of the training instructions: where
/// they do, a language-conditioned policy may get credit from the words alone.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WordsRow {
    /// Level.
    pub level: String,
    /// Task.
    pub task: String,
    /// Episodes (each seed once).
    pub episodes: u64,
    /// Of which every word of the instruction occurs in the training instructions.
    pub all_seen: u64,
    /// The words of its instructions that the training instructions never have.
    pub new_words: Vec<String>,
}

/// One policy's success at one level in the scenes that held the target's twin and in those
/// that did not: where only the instruction's colour or the video's hand says which of two
/// objects to act on, against where the object's type alone says it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwinRow {
    /// The policy.
    pub policy: String,
    /// Its variant.
    pub variant: String,
    /// Level.
    pub level: String,
    /// Episodes with the twin on the table.
    pub with_twin: Cell,
    /// Episodes without it (of tasks with a free target).
    pub without: Cell,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The pipeline it reports on.
    pub pipeline: String,
    /// The generators of the human videos.
    pub generators: Vec<String>,
    /// The policies and where they came from.
    pub policies: Vec<PolicyInfo>,
    /// Table 1.
    pub table1: Vec<Row>,
    /// Table 1 by task, in level then task order.
    #[serde(default)]
    pub by_task: Vec<TaskRow>,
    /// Table 3: Gen2Act policies with co-training on and off, and the policies of every other
    /// variant that has both (in Table 1's order).
    pub table3: Vec<Row>,
    /// Failure analysis, per policy and level.
    pub failures: Vec<FailureRow>,
    /// Per OTG and MTG task, whether its instructions' words occur in training.
    #[serde(default)]
    pub words: Vec<WordsRow>,
    /// Success with and without the target's twin in the scene, per policy and level (the
    /// levels whose records say; none before the records' version 8).
    #[serde(default)]
    pub twins: Vec<TwinRow>,
    /// Episodes counted.
    pub episodes: usize,
    /// Where the rollouts' time went.
    pub timing: Timing,
    /// Table 2: long-horizon chains.
    #[serde(default)]
    pub table2: Vec<ChainRow>,
    /// Table 2 by recipe, runs pooled (episodes summed); empty where every recipe has one run.
    #[serde(default)]
    pub table2_pooled: Vec<ChainRow>,
    /// Where the chains' plans came from.
    #[serde(default)]
    pub planners: Vec<String>,
    /// The episodes with an animated preview.
    #[serde(default)]
    pub previews: Vec<Preview>,
    /// The matched comparisons, checked: every policy on a (level, task, seed) saw the same
    /// generated video (hence the same first frame).
    #[serde(default)]
    pub matched: Matched,
    /// Episode records left out as repeats of one already counted.
    #[serde(default)]
    pub repeats: Repeats,
    /// Table 1 pooled over the runs of each recipe that has more than one.
    #[serde(default)]
    pub pooled: Vec<PooledRow>,
    /// Gen2Act against every other recipe on the episodes both ran.
    #[serde(default)]
    pub paired: Vec<PairedRow>,
    /// The cells of `paired` that were tested (had discordant pairs): the family Holm's
    /// correction adjusts over.
    #[serde(default)]
    pub paired_tests: usize,
    /// The comparisons `paired` was narrowed to ([`Report::compare`]), as (first, second)
    /// policy names; empty for every Gen2Act recipe against every other.
    #[serde(default)]
    pub compared: Vec<(String, String)>,
    /// Reaching the task's start point, per recipe (every recipe, its runs pooled).
    #[serde(default)]
    pub reach: Vec<ReachRow>,
    /// `reach` by task, in level then task order.
    #[serde(default)]
    pub reach_by_task: Vec<ReachTaskRow>,
    /// The comparisons of `paired` with reaching as the outcome, on the episodes that
    /// measured it.
    #[serde(default)]
    pub paired_reach: Vec<PairedRow>,
    /// The cells of `paired_reach` that were tested: a family of its own for Holm's method
    /// (a secondary measure is not spent from the success comparisons' family).
    #[serde(default)]
    pub paired_reach_tests: usize,
    /// The paired comparisons of Table 2: whole chains completed, over the same activities
    /// and seeds, by the activity's level; Holm's family of its own.
    #[serde(default)]
    pub paired_chains: Vec<PairedRow>,
    /// Tests in `paired_chains`' Holm family.
    #[serde(default)]
    pub paired_chains_tests: usize,
    /// Every recipe against every other, in both orders, for success, reaching and chains:
    /// what [`Report::compare`] takes a chosen pair from when it is not one of the Gen2Act
    /// comparisons. Not written out.
    #[serde(skip)]
    every: [Vec<PairedRow>; 3],
}

/// How many (level, task, seed) episodes every policy saw with the same generated video,
/// and the ones where they did not.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Matched {
    /// Episodes whose policies all saw one video.
    pub episodes: u64,
    /// `level/task/seed` of the others.
    pub mismatched: Vec<String>,
}

/// Records of an episode already counted: the same policy on the same (level, task, seed),
/// run again by another eval stage that shares seeds with the first, or the same (level,
/// activity, seed) run again by another chain stage. The report counts the first record
/// only, so that no interval and no paired comparison counts an episode twice.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Repeats {
    /// Eval episode records left out.
    pub episodes: u64,
    /// Chain episode records left out.
    #[serde(default)]
    pub chains: u64,
    /// `policy level/task/seed` (or `level/activity/seed`) of those that ended otherwise than
    /// the counted one, or saw another generated video (the evaluation is deterministic, so
    /// none should).
    pub differing: Vec<String>,
}

/// One policy on one activity: how many episodes got through each step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainRow {
    /// The activity.
    pub activity: String,
    /// Its level.
    pub level: String,
    /// Its steps (task names).
    pub steps: Vec<String>,
    /// The policy's stage.
    pub policy: String,
    /// Its variant.
    pub variant: String,
    /// Success up to and including each step.
    pub up_to: Vec<Cell>,
    /// Reaching each step's start point, of the episodes that attempted the step; empty
    /// cells (no median) where the records predate the measure.
    #[serde(default)]
    pub reached: Vec<ReachCell>,
    /// In a pooled row, the recipe's runs (`policy` is the first); empty in a policy's row.
    #[serde(default)]
    pub runs: Vec<String>,
    /// Where the chains broke: for each step, the episodes whose first failure it was, and of
    /// those the ones whose step video was implausible. Empty in reports made before it.
    #[serde(default)]
    pub broke: Vec<(u64, u64)>,
}

/// An episode's animated preview (the generated video beside the rollout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preview {
    /// The policy.
    pub policy: String,
    /// Task (eval) or activity (chain).
    pub what: String,
    /// Level.
    pub level: String,
    /// Seed.
    pub seed: u64,
    /// Whether the episode (every step of a chain) succeeded.
    pub success: bool,
    /// The preview's artifact id.
    pub artifact: String,
    /// Its file name beside the report, once written there.
    pub file: String,
}

/// The evaluation's cost, summed over its episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Seconds of rollout wall time.
    pub wall_s: f64,
    /// Episodes per hour per core: one rollout runs on one core.
    pub episodes_per_hour_per_core: f64,
    /// Share of the rollouts' time in physics and control.
    pub physics: f64,
    /// In rendering.
    pub render: f64,
    /// In policy inference.
    pub inference: f64,
    /// The rest (resizing, bookkeeping inside the rollout).
    pub other: f64,
    /// Wall time of the eval tasks outside the rollouts (video generation, loading policies,
    /// reporting), as a share of the tasks' total, when known.
    pub outside_rollouts: Option<f64>,
}

/// The paper's name of a variant.
pub fn label(variant: &str) -> &str {
    match variant {
        "rt1" => "RT1",
        "rt1-gc" => "RT1-GC",
        "vid2robot" => "Video policy on real human videos",
        "gen2act-notrack" => "Gen2Act without tracks",
        "gen2act" => "Gen2Act",
        other => other,
    }
}

/// Records for the report's tests (here and in `paired`).
#[cfg(test)]
mod fixtures {
    use protocol::records::{EpisodeRecord, PolicyInfo};

    /// A policy of `variant` trained once, with no seed or recipe recorded.
    pub fn policy(policy: &str, variant: &str) -> PolicyInfo {
        PolicyInfo {
            policy: policy.into(),
            variant: variant.into(),
            checkpoint: "c".repeat(64),
            config: "tiny".into(),
            dataset: "d".repeat(64),
            mixture: Vec::new(),
            steps: 1,
            label_sigma: 0.0,
            seed: None,
            recipe: String::new(),
            settings: Vec::new(),
        }
    }

    /// An eval shard of the simulator's generator with these policies and episodes.
    pub fn eval_shard(policies: Vec<PolicyInfo>, episodes: Vec<EpisodeRecord>) -> protocol::records::EvalShard {
        protocol::records::EvalShard {
            version: protocol::records::EVAL_VERSION,
            format: "gen2act.eval".into(),
            generator: "sim@1".into(),
            policies,
            episodes,
            task_timing: Default::default(),
        }
    }

    /// An episode of `policy` on `task` at `level` and `seed` that ended by `reason`, on the
    /// seed's generated video.
    pub fn episode(
        policy: &str,
        level: &str,
        task: &str,
        seed: u64,
        reason: protocol::records::EndReason,
    ) -> EpisodeRecord {
        EpisodeRecord {
            policy: policy.into(),
            variant: if policy == "g" { "gen2act" } else { "rt1" }.into(),
            task: task.into(),
            level: level.into(),
            seed,
            success: reason == protocol::records::EndReason::Success,
            steps: 9,
            reason,
            plausibility: protocol::records::Plausibility::Plausible,
            wall_s: 1.0,
            physics_s: 0.5,
            render_s: 0.2,
            inference_s: 0.2,
            preview: None,
            actions_digest: String::new(),
            video_digest: format!("v{seed}"),
            closest_cm: None,
            end_cm: None,
            grasped: None,
            new_words: Vec::new(),
            twin: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fixtures::{episode, eval_shard, policy};
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 8 of 10: the textbook interval is [0.490, 0.943].
        let (lo, hi) = wilson(8, 10);
        assert!((lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson(0, 5);
        assert!(lo == 0.0 && (hi - 0.4345).abs() < 1e-3, "{hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    fn step(task: &str, success: bool) -> protocol::records::StepRecord {
        protocol::records::StepRecord {
            task: task.into(),
            success,
            steps: 5,
            reason: if success {
                protocol::records::EndReason::Success
            } else {
                protocol::records::EndReason::StepLimit
            },
            plausibility: protocol::records::Plausibility::Plausible,
            wall_s: 1.0,
            // Here every success reached its start point and no failure did.
            closest_cm: Some(if success { 1.0 } else { 10.0 }),
            end_cm: None,
            grasped: Some(success),
        }
    }

    /// A chain episode of `policy` on activity `tidy` at `level`.
    fn chain_record(
        policy: &str,
        variant: &str,
        level: &str,
        seed: u64,
        steps: Vec<protocol::records::StepRecord>,
    ) -> protocol::records::ChainRecord {
        protocol::records::ChainRecord {
            policy: policy.into(),
            variant: variant.into(),
            activity: "tidy".into(),
            level: level.into(),
            seed,
            completed: steps.iter().take_while(|s| s.success).count() as u32,
            steps,
            preview: None,
        }
    }

    /// A chain shard of activity `tidy` planned as `steps` at `level`.
    fn chain_shard(
        level: protocol::stage::Level,
        steps: &[&str],
        policies: Vec<PolicyInfo>,
        episodes: Vec<protocol::records::ChainRecord>,
    ) -> ChainShard {
        let plan = protocol::records::PlannedActivity {
            name: "tidy".into(),
            description: "x".into(),
            level,
            steps: steps.iter().map(|s| s.to_string()).collect(),
        };
        ChainShard {
            version: protocol::records::CHAIN_VERSION,
            format: protocol::records::CHAIN_FORMAT.into(),
            generator: "sim@1".into(),
            planner: "builtin".into(),
            activities: vec![plan],
            policies,
            episodes,
        }
    }

    #[test]
    fn table2_counts_success_up_to_each_step() {
        let run = |seed, steps| chain_record("g", "gen2act", "MG", seed, steps);
        let shard = chain_shard(
            protocol::stage::Level::MG,
            &["a", "b", "c"],
            vec![policy("g", "gen2act")],
            vec![
                run(1, vec![step("a", true), step("b", true), step("c", true)]),
                run(2, vec![step("a", true), step("b", false)]),
                run(3, vec![step("a", false)]),
                run(4, vec![step("a", true), step("b", true), step("c", false)]),
            ],
        );
        let r = Report::from_shards("p", &[], std::slice::from_ref(&shard)).expect("report");
        let counts: Vec<(u64, u64)> = r.table2[0].up_to.iter().map(|c| (c.successes, c.episodes)).collect();
        assert_eq!(counts, [(3, 4), (2, 4), (1, 4)]);
        assert!(r.markdown().contains("| policy | 1: a | 2: b | 3: c |"), "{}", r.markdown());
        // Reaching counts the episodes that attempted each step: all 4 tried a, the 3 that
        // did a tried b, the 2 that did b tried c.
        let reached: Vec<(u64, u64)> =
            r.table2[0].reached.iter().map(|c| (c.reached.successes, c.reached.episodes)).collect();
        assert_eq!(reached, [(3, 4), (2, 3), (1, 2)]);
        assert_eq!(r.table2[0].reached[2].median_cm, Some(5.5), "the median of 1 and 10 cm");
        assert!(r.markdown().contains("### Chains: reaching each step's start point"), "{}", r.markdown());
        // Records from before the measure read with no reaching, and the section is left out.
        let mut old = shard;
        old.episodes.iter_mut().flat_map(|e| &mut e.steps).for_each(|s| s.closest_cm = None);
        let md = Report::from_shards("p", &[], &[old]).expect("report").markdown();
        assert!(md.contains("Table 2") && !md.contains("### Chains: reaching"), "{md}");
        let legacy: super::ChainRow =
            serde_json::from_value(serde_json::json!({ "activity": "tidy", "level": "MG", "steps": ["a"],
                "policy": "g", "variant": "gen2act", "up_to": [] }))
            .expect("a row without reaching");
        assert!(legacy.reached.is_empty());
        let step: protocol::records::StepRecord = serde_json::from_value(serde_json::json!({ "task": "a",
            "success": true, "steps": 5, "reason": "success", "plausibility": "plausible", "wall_s": 1.0 }))
        .expect("a version-1 step record");
        assert_eq!(step.closest_cm, None);
    }

    #[test]
    fn table2_pools_a_recipes_runs_and_keeps_a_single_run_as_it_is() {
        let run_of =
            |name: &str, seed| PolicyInfo { seed: Some(seed), recipe: "g-recipe".into(), ..policy(name, "gen2act") };
        let record =
            |p: &str, seed, steps| chain_record(p, if p == "r" { "rt1" } else { "gen2act" }, "OTG", seed, steps);
        let shard = chain_shard(
            protocol::stage::Level::OTG,
            &["a", "b"],
            vec![run_of("g", 0), run_of("g-seed1", 1), policy("r", "rt1")],
            vec![
                record("g", 1, vec![step("a", true), step("b", true)]),
                record("g", 2, vec![step("a", false)]),
                record("g-seed1", 1, vec![step("a", true), step("b", false)]),
                record("g-seed1", 2, vec![step("a", true), step("b", true)]),
                record("r", 1, vec![step("a", false)]),
                record("r", 2, vec![step("a", true), step("b", false)]),
            ],
        );
        let r = Report::from_shards("p", &[], &[shard]).expect("report");
        assert_eq!(r.table2.len(), 3, "a row per policy");
        let counts = |t: &ChainRow| -> Vec<(u64, u64)> { t.up_to.iter().map(|c| (c.successes, c.episodes)).collect() };
        let pooled = &r.table2_pooled;
        assert_eq!(pooled.len(), 2, "{pooled:?}");
        assert_eq!(
            (pooled[0].policy.as_str(), pooled[0].runs.len()),
            ("r", 0),
            "RT1 first (Table 1's order), as it is"
        );
        assert_eq!(counts(&pooled[0]), [(1, 2), (0, 2)]);
        assert_eq!(
            (pooled[1].policy.as_str(), pooled[1].runs.as_slice()),
            ("g", ["g".to_string(), "g-seed1".into()].as_slice())
        );
        assert_eq!(counts(&pooled[1]), [(3, 4), (2, 4)], "the two runs of g summed");
        // Step b was attempted by the three episodes that did a; two of them reached it.
        let b = &r.table2_pooled[1].reached[1];
        assert_eq!((b.reached.successes, b.reached.episodes), (2, 3));
        let md = r.markdown();
        assert!(md.contains("### Table 2 pooled over training runs") && md.contains("(`g`, `g-seed1`)"), "{md}");
        // Whole chains paired, g's first run against r's only run (seeds 1 and 2): g did the
        // whole chain on seed 1 where r did not, neither on seed 2.
        assert_eq!(r.paired_chains.len(), 1, "{:?}", r.paired_chains);
        let c = &r.paired_chains[0];
        assert_eq!((c.first.name.as_str(), c.second.name.as_str(), c.runs), ("g", "r", 1));
        assert_eq!((c.all.pairs, c.all.first_only, c.all.second_only), (2, 1, 0), "{c:?}");
        assert_eq!(r.paired_chains_tests, 3, "OTG, the unseen levels and overall");
        assert!(md.contains("### Paired comparisons of whole chains"), "{md}");
        // Run by run, each of g's runs against r's one: g on seed 1, g-seed1 on seed 2.
        let runs: Vec<(&str, u64, u64)> =
            c.by_run.iter().map(|p| (p.second.as_str(), p.all.first_only, p.all.second_only)).collect();
        assert_eq!(runs, [("r", 1, 0), ("r", 1, 0)], "{c:?}");
        assert_eq!(c.run_signs(None), super::RunSigns { ahead: 2, behind: 0, even: 0 });
        assert!(md.contains("| OTG | 1:0, 1:0 | 2:0 (0) | 0.500 |"), "{md}");
        // `--compare` finds a pair that only chains compare, and narrows that family too.
        let mut narrowed = r.clone();
        narrowed.compare(&[("g-seed1".into(), "r".into())]).expect("a chain-only pair");
        assert_eq!((narrowed.paired_chains.len(), narrowed.paired.len()), (1, 0));
        assert!(narrowed.compare(&[("g".into(), "nobody".into())]).is_err());
    }

    #[test]
    fn compare_narrows_the_paired_table_and_its_family() {
        use protocol::records::EndReason::{StepLimit, Success};
        let info =
            |name: &str, variant: &str| PolicyInfo { seed: Some(0), recipe: name.into(), ..policy(name, variant) };
        let mut episodes = Vec::new();
        // g wins 12 of 12 against r, and against c 6 to 6; the two others tie with each other.
        // Reaching: measured at G alone; g reaches on every seed, r on none, c on the odd ones.
        let near = |mut e: protocol::records::EpisodeRecord, cm: f64| {
            e.closest_cm = Some(cm);
            e
        };
        for seed in 0..12 {
            episodes.push(near(episode("g", "G", "push", seed, Success), 1.0));
            episodes.push(near(episode("r", "G", "push", seed, StepLimit), 20.0));
            let c = episode("c", "G", "push", seed, if seed < 6 { StepLimit } else { Success });
            episodes.push(near(c, if seed % 2 == 1 { 2.0 } else { 9.0 }));
        }
        for seed in 0..6 {
            episodes.push(episode("g", "OTG", "push", 100 + seed, StepLimit));
            episodes.push(episode("c", "OTG", "push", 100 + seed, Success));
        }
        let shard = eval_shard(vec![info("g", "gen2act"), info("r", "rt1"), info("c", "rt1-gc")], episodes);
        let all = Report::from_shards("p", &[shard], &[]).expect("report");
        assert_eq!(all.paired.len(), 2);
        // Tested: g:r at G, over the unseen levels and overall; g:c at G, OTG, over the unseen
        // levels and overall (its MG and MTG cells have no episodes).
        assert_eq!(all.paired_tests, 7);
        let mut one = all.clone();
        one.compare(&[("r".into(), "g".into())]).expect("either order");
        assert_eq!(one.paired.len(), 1);
        assert_eq!(one.paired[0].second.name, "r");
        assert_eq!(one.paired_tests, 3, "the family is the chosen comparison's cells");
        let g = one.paired[0].levels[1];
        assert_eq!((g.first_only, g.second_only), (12, 0));
        assert!((g.holm - 3.0 * g.p).abs() < 1e-15, "three tests of one p: tripled");
        assert!(g.holm < all.paired[0].levels[1].holm, "a smaller family adjusts less");
        assert!(one.markdown().contains("chosen with `--compare`"), "{}", one.markdown());
        // The reaching comparisons are narrowed alike, with a family of their own.
        assert_eq!((all.paired_reach.len(), all.paired_reach_tests), (2, 6), "G, unseen and overall, twice");
        assert_eq!(one.paired_reach.len(), 1);
        assert_eq!(one.paired_reach[0].second.name, "r");
        let reach = one.paired_reach[0].levels[1];
        assert_eq!((reach.first_only, reach.second_only, one.paired_reach_tests), (12, 0, 3));
        let c = &all.reach.iter().find(|r| r.recipe.name == "c").expect("c's row").levels[1];
        assert_eq!((c.reached.successes, c.reached.episodes, c.median_cm), (6, 12, Some(5.5)));
        let err = all.clone().compare(&[("g".into(), "nobody".into())]).expect_err("unknown policy");
        assert!(err.contains("`nobody`") && err.contains("g:r, g:c"), "{err}");
        // Two baselines are not among the Gen2Act comparisons, and are compared in the order
        // asked, on the episodes both ran.
        let mut baselines = all.clone();
        baselines.compare(&[("c".into(), "r".into())]).expect("any two policies of one evaluation");
        assert_eq!(baselines.paired.len(), 1);
        let row = &baselines.paired[0];
        assert_eq!((row.first.name.as_str(), row.second.name.as_str()), ("c", "r"));
        let flipped = {
            let mut b = all.clone();
            b.compare(&[("r".into(), "c".into())]).expect("the other order");
            b.paired[0].clone()
        };
        assert_eq!(flipped.all.pairs, row.all.pairs);
        assert_eq!((flipped.all.first_only, flipped.all.second_only), (row.all.second_only, row.all.first_only));
        assert!((flipped.all.difference + row.all.difference).abs() < 1e-12);
        assert_eq!(baselines.paired_reach.len(), 1, "reaching narrowed alike");
    }

    #[test]
    fn an_episode_run_by_two_eval_stages_is_counted_once() {
        use protocol::records::EndReason::{StepLimit, Success};
        let won = |seed: u64| if seed.is_multiple_of(2) { Success } else { StepLimit };
        // The first stage: g and r on seeds 0-3. The second: g on seeds 0-7, its first four
        // the first stage's episodes again, one of them (seed 3) recorded as ending otherwise.
        let first = eval_shard(
            vec![policy("g", "gen2act"), policy("r", "rt1")],
            (0..4)
                .flat_map(|seed| {
                    [episode("g", "G", "push", seed, won(seed)), episode("r", "G", "push", seed, StepLimit)]
                })
                .collect(),
        );
        let second = eval_shard(
            vec![policy("g", "gen2act")],
            (0..8).map(|seed| episode("g", "G", "push", seed, if seed == 3 { Success } else { won(seed) })).collect(),
        );
        let r = Report::from_shards("p", &[first, second], &[]).expect("report");
        assert_eq!(r.episodes, 12, "4 of g's 12 records repeat an episode");
        assert_eq!(r.repeats, Repeats { episodes: 4, chains: 0, differing: vec!["g G/push/3".into()] });
        let g = &r.table1.iter().find(|t| t.policy == "g").expect("g's row").levels[1];
        assert_eq!((g.successes, g.episodes), (4, 8), "the first record of seed 3 counts");
        let pair = r.paired.iter().find(|p| p.second.name == "r").expect("g against r");
        assert_eq!((pair.levels[1].pairs, pair.levels[1].first_only), (4, 2), "each episode paired once");
        assert_eq!(r.timing.wall_s, 16.0, "what the rollouts cost counts every record");
        let md = r.markdown();
        assert!(md.contains("Left out: 4 episode records that repeat an episode already counted"), "{md}");
        assert!(md.contains("1 of them ended otherwise or saw another video: g G/push/3"), "{md}");
        // The failure analysis has a row for each policy at the level evaluated, and none of
        // its videos was implausible.
        assert!(md.contains("| Gen2Act (`g`) | G | 8 | 4 | 0 | 0 | 0 | 0% |") && !md.contains("| MG | 0 |"), "{md}");
        assert_eq!(r.failures.len(), 2, "a row per policy and level evaluated");
        let alone = eval_shard(vec![policy("r", "rt1")], vec![episode("r", "G", "push", 1, Success)]);
        let once = Report::from_shards("p", &[alone], &[]).expect("report");
        assert_eq!(once.repeats, Repeats::default());
        assert!(!once.markdown().contains("Left out"));
        assert!(once.markdown().contains("| RT1 (`r`) | G | 1 | 0 | 0 | 0 | 0 | 0% |"), "{}", once.markdown());
    }

    #[test]
    fn a_chain_run_by_two_chain_stages_is_counted_once() {
        let done = || vec![step("a", true), step("b", true)];
        let run = |p: &str, seed, steps| chain_record(p, if p == "r" { "rt1" } else { "gen2act" }, "MG", seed, steps);
        let policies = || vec![policy("g", "gen2act"), policy("r", "rt1")];
        // The first stage: g completes seeds 0-3, r none. The second: seeds 0-5 again for g, its
        // seed 2 recorded as failing the second step.
        let first = chain_shard(
            protocol::stage::Level::MG,
            &["a", "b"],
            policies(),
            (0..4).flat_map(|seed| [run("g", seed, done()), run("r", seed, vec![step("a", false)])]).collect(),
        );
        let second = chain_shard(
            protocol::stage::Level::MG,
            &["a", "b"],
            vec![policy("g", "gen2act")],
            (0..6)
                .map(|seed| run("g", seed, if seed == 2 { vec![step("a", true), step("b", false)] } else { done() }))
                .collect(),
        );
        let r = Report::from_shards("p", &[], &[first, second]).expect("report");
        assert_eq!(r.repeats, Repeats { episodes: 0, chains: 4, differing: vec!["g MG/tidy/2".into()] });
        let g = r.table2.iter().find(|t| t.policy == "g").expect("g's row");
        let counts: Vec<(u64, u64)> = g.up_to.iter().map(|c| (c.successes, c.episodes)).collect();
        assert_eq!(counts, [(6, 6), (6, 6)], "six chains, the first record of seed 2 counted");
        let pair = r.paired_chains.iter().find(|p| p.second.name == "r").expect("g against r");
        assert_eq!((pair.all.pairs, pair.all.first_only), (4, 4), "each chain paired once");
        let md = r.markdown();
        assert!(md.contains("Left out: 4 chain records that repeat a chain already counted"), "{md}");
        assert!(md.contains("1 of them ended otherwise or saw another video: g MG/tidy/2"), "{md}");
    }

    #[test]
    fn table3_lists_every_variant_evaluated_with_and_without_co_training() {
        use protocol::records::EndReason::{StepLimit, Success};
        let teleop = |p: PolicyInfo| PolicyInfo {
            mixture: vec![
                protocol::stage::MixtureComponent { source: "expert".into(), weight: 1.0 },
                protocol::stage::MixtureComponent { source: "teleop".into(), weight: 0.5 },
            ],
            ..p
        };
        let policies = vec![
            policy("g", "gen2act"),
            teleop(policy("g-co", "gen2act")),
            policy("r", "rt1"),
            teleop(policy("r-co", "rt1")),
            policy("c", "rt1-gc"),
        ];
        let episodes = policies
            .iter()
            .map(|p| {
                let won = p.policy.ends_with("-co");
                protocol::records::EpisodeRecord {
                    variant: p.variant.clone(),
                    ..episode(&p.policy, "MG", "push", 1, if won { Success } else { StepLimit })
                }
            })
            .collect();
        let shard = eval_shard(policies, episodes);
        let r = Report::from_shards("p", &[shard], &[]).expect("report");
        let rows: Vec<(&str, bool)> = r.table3.iter().map(|t| (t.policy.as_str(), t.cotrained)).collect();
        // RT1-GC was trained one way only; Gen2Act is listed whatever it has (the paper's rows).
        assert_eq!(rows, [("r", false), ("r-co", true), ("g", false), ("g-co", true)]);
        assert_eq!(r.table3[1].levels[0].successes, 1);
        let md = r.markdown();
        assert!(md.contains("| RT1, co-training on (`r-co`) | 1/1"), "{md}");
        assert!(md.contains("| Gen2Act, co-training off (`g`) | 0/1"), "{md}");
        let only = eval_shard(vec![policy("g", "gen2act"), policy("r", "rt1")], Vec::new());
        let only_gen2act = Report::from_shards("p", &[only], &[]).expect("report");
        assert_eq!(only_gen2act.table3.iter().map(|t| t.policy.as_str()).collect::<Vec<_>>(), ["g"]);
    }

    #[test]
    fn the_run_table_shows_a_level_only_a_later_run_ran() {
        use protocol::records::EndReason::{StepLimit, Success};
        let run = |name: &str, seed| PolicyInfo { seed: Some(seed), recipe: "g".into(), ..policy(name, "gen2act") };
        // Against r's one run: g0 ran G alone, g1 ran G and OTG.
        let shard = eval_shard(
            vec![run("g0", 0), run("g1", 1), policy("r", "rt1")],
            vec![
                episode("g0", "G", "push", 1, Success),
                episode("g1", "G", "push", 1, Success),
                episode("g1", "OTG", "push", 2, Success),
                episode("r", "G", "push", 1, StepLimit),
                episode("r", "OTG", "push", 2, StepLimit),
            ],
        );
        let r = Report::from_shards("p", &[shard], &[]).expect("report");
        let row = r.paired.iter().find(|p| p.second.name == "r").expect("g against r");
        assert_eq!(row.levels[2].pairs, 0, "the comparison's own cells are g0's");
        let md = r.markdown();
        assert!(md.contains("| G | 1:0, 1:0 | 2:0 (0) | 0.500 |"), "{md}");
        assert!(md.contains("| OTG | 1:0 | 1:0 (0) | 1.000 |"), "{md}");
    }

    #[test]
    fn distinct_action_sequences_tell_a_policy_that_replays_one_trajectory() {
        use protocol::records::EndReason::{StepLimit, Success};
        let acted = |policy: &str, seed: u64, digest: &str| protocol::records::EpisodeRecord {
            actions_digest: digest.into(),
            ..episode(policy, "G", "pick", seed, if seed == 1 { Success } else { StepLimit })
        };
        let shard = eval_shard(
            vec![policy("g", "gen2act"), policy("r", "rt1")],
            vec![
                acted("g", 1, "a1"),
                acted("g", 2, "a2"),
                acted("g", 3, "a3"),
                acted("r", 1, "same"),
                acted("r", 2, "same"),
                acted("r", 3, "other"),
                // A record from before digests counts in success, not here.
                episode("r", "G", "pick", 4, StepLimit),
            ],
        );
        let r = Report::from_shards("p", &[shard], &[]).expect("report");
        let order: Vec<&str> = r.policies.iter().map(|p| p.policy.as_str()).collect();
        let (g, rt) =
            (order.iter().position(|p| *p == "g").expect("g"), order.iter().position(|p| *p == "r").expect("r"));
        assert_eq!(r.by_task[0].distinct[g], (3, 3));
        assert_eq!(r.by_task[0].distinct[rt], (2, 3));
        assert_eq!(r.by_task[0].cells[rt].episodes, 4);
        let md = r.markdown();
        assert!(md.contains("### Distinct action sequences by task"), "{md}");
        let row = md.lines().skip_while(|l| !l.starts_with("### Distinct")).find(|l| l.starts_with("| G | pick |"));
        let want = if g < rt { "| G | pick | 3/3 | 2/3 |" } else { "| G | pick | 2/3 | 3/3 |" };
        assert_eq!(row, Some(want), "{md}");
        let none = eval_shard(vec![policy("r", "rt1")], vec![episode("r", "G", "pick", 1, StepLimit)]);
        let old = Report::from_shards("p", &[none], &[]).expect("report");
        assert!(old.by_task[0].distinct.is_empty(), "no digests, no counts");
        assert!(!old.markdown().contains("Distinct action sequences"));
    }

    #[test]
    fn success_by_task_adds_up_to_table1() {
        use protocol::records::EndReason::{StepLimit, Success, Terminated};
        let shard = eval_shard(
            vec![
                PolicyInfo { settings: vec!["train.track_weight=0.25".into()], ..policy("g", "gen2act") },
                PolicyInfo { label_sigma: 4.0, ..policy("r", "rt1") },
            ],
            vec![
                episode("g", "G", "push", 1, Success),
                episode("r", "G", "push", 1, Terminated),
                episode("g", "G", "pick", 2, StepLimit),
                episode("r", "G", "pick", 2, Success),
                episode("g", "MG", "push", 3, Terminated),
                episode("r", "MG", "push", 3, Success),
            ],
        );
        let r = Report::from_shards("p", &[shard], &[]).expect("report");
        let rows: Vec<(&str, &str)> = r.by_task.iter().map(|t| (t.level.as_str(), t.task.as_str())).collect();
        assert_eq!(rows, [("MG", "push"), ("G", "pick"), ("G", "push")], "level order, then task");
        let order: Vec<&str> = r.policies.iter().map(|p| p.policy.as_str()).collect();
        for (k, policy) in order.iter().enumerate() {
            let row = r.table1.iter().find(|t| t.policy == *policy).expect("row");
            for (l, level) in LEVELS.iter().enumerate() {
                let (s, n) = r
                    .by_task
                    .iter()
                    .filter(|t| t.level == *level)
                    .fold((0, 0), |(s, n), t| (s + t.cells[k].successes, n + t.cells[k].episodes));
                assert_eq!((s, n), (row.levels[l].successes, row.levels[l].episodes), "{policy} {level}");
            }
        }
        let g = order.iter().position(|p| *p == "g").expect("g");
        assert_eq!(r.by_task[0].ends[g].get("terminated"), Some(&1));
        let md = r.markdown();
        assert!(md.contains("## Success by task"), "{md}");
        let provenance = |policy: &str| md.lines().find(|l| l.starts_with(&format!("| `{policy}` |"))).unwrap_or("");
        assert!(provenance("g").contains("| one-hot |"), "{md}");
        assert!(provenance("r").contains("| Gaussian, sigma 4 bins |"), "{md}");
        assert!(provenance("g").contains("| tiny | `train.track_weight=0.25` | 1 |"), "{md}");
        assert!(provenance("r").contains("| tiny | - | 1 |"), "{md}");
        for reason in [Success, Terminated, StepLimit] {
            assert_eq!(serde_json::to_value(reason).expect("json"), reason.as_str(), "records spell it the same");
        }
    }

    #[test]
    fn success_is_split_by_the_targets_twin_where_the_records_say() {
        use protocol::records::EndReason::{StepLimit, Success};
        let mut episodes = Vec::new();
        // RT1 succeeds without the twin (even seeds) and fails with it (odd ones) at G; at
        // MTG no record says (no free target), so there is no row.
        for seed in 0..8 {
            let twin = seed % 2 == 1;
            let mut e = episode("r", "G", "push", seed, if twin { StepLimit } else { Success });
            e.twin = Some(twin);
            episodes.push(e);
            let mut g = episode("g", "G", "push", seed, if seed < 6 { Success } else { StepLimit });
            g.twin = Some(twin);
            episodes.push(g);
            episodes.push(episode("r", "MTG", "press", 100 + seed, StepLimit));
        }
        let shard = eval_shard(vec![policy("g", "gen2act"), policy("r", "rt1")], episodes);
        let r = Report::from_shards("p", &[shard], &[]).expect("report");
        let cells: Vec<_> = r
            .twins
            .iter()
            .map(|t| {
                (t.policy.as_str(), t.level.as_str(), t.with_twin.successes, t.with_twin.episodes, t.without.successes)
            })
            .collect();
        assert_eq!(cells, [("r", "G", 0, 4, 4), ("g", "G", 3, 4, 3)], "in Table 1's order: RT1 first");
        let md = r.markdown();
        assert!(md.contains("### With and without the target's twin"), "{md}");
        assert!(md.contains("| RT1 (`r`) | G | 0/4 (0% [0, 49]) | 4/4 (100% [51, 100]) |"), "{md}");
        // Records from before version 8 say nothing: no rows, no section.
        let old = eval_shard(vec![policy("r", "rt1")], vec![episode("r", "G", "push", 1, Success)]);
        let r = Report::from_shards("p", &[old], &[]).expect("report");
        assert!(r.twins.is_empty() && !r.markdown().contains("target's twin"));
    }
}
