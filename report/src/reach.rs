//! Reaching: how close each episode's gripper came to the point where the task's motion
//! starts ([`EpisodeRecord::closest_cm`]), by recipe and level.
//!
//! Where a motion is new (MTG) success is rare, and a success rate of zero cannot tell a
//! policy that went to the right fixture and fumbled from one that went elsewhere. The start
//! point is where the expert and the generated video's hand go first, so an episode that
//! came within [`REACH_CM`] of it went where the video went. It is a secondary measure:
//! reaching is not enough for success, and a task that can be done from elsewhere (a drawer
//! pushed shut away from the expert's start point) succeeds without it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::paired::Recipe;
use super::{Cell, LEVELS};
use protocol::records::EpisodeRecord;

/// An episode reached the task's start point when its grip centre came this close, cm: a
/// little over the expert's own waypoint tolerance (1.2 cm), and well under the distances
/// between the table's objects and fixtures.
pub const REACH_CM: f64 = 3.0;

/// Whether an episode reached its task's start point (None where it was not measured).
pub fn reached(e: &EpisodeRecord) -> Option<bool> {
    e.closest_cm.map(|d| d <= REACH_CM)
}

/// Reaching for each step of a chain: `i`'s cell counts the chain episodes that attempted
/// step `i` (every earlier step succeeded) and measured their approach.
pub fn chain_steps(runs: &[&protocol::records::ChainRecord], steps: usize) -> Vec<ReachCell> {
    (0..steps).map(|i| ReachCell::new(runs.iter().filter_map(|r| r.steps.get(i)?.closest_cm).collect())).collect()
}

/// A recipe's episodes of one level that measured their approach.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReachCell {
    /// `successes` counts the episodes that reached the start point, out of the measured ones.
    pub reached: Cell,
    /// Median closest approach, cm; None without measured episodes.
    pub median_cm: Option<f64>,
}

impl ReachCell {
    fn new(mut distances: Vec<f64>) -> Self {
        distances.sort_by(f64::total_cmp);
        let n = distances.len();
        let median_cm = match n {
            0 => None,
            _ if n % 2 == 1 => Some(distances[n / 2]),
            _ => Some((distances[n / 2 - 1] + distances[n / 2]) / 2.0),
        };
        let within = distances.iter().filter(|d| **d <= REACH_CM).count() as u64;
        ReachCell { reached: Cell::new(within, n as u64), median_cm }
    }

    /// `30/96 (31% [23, 41]), median 4.2 cm`.
    pub fn text(&self) -> String {
        match self.median_cm {
            None => "-".into(),
            Some(m) => format!("{}, median {m:.1} cm", self.reached.text()),
        }
    }
}

/// One recipe, its runs' episodes together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReachRow {
    /// The recipe.
    pub recipe: Recipe,
    /// By level, in [`LEVELS`] order.
    pub levels: Vec<ReachCell>,
}

/// A row per recipe, in `recipes` order; empty when no episode measured its approach
/// (records from before the measure).
pub fn rows<'a>(recipes: &[Recipe], episodes: impl Iterator<Item = &'a EpisodeRecord> + Clone) -> Vec<ReachRow> {
    if !episodes.clone().any(|e| e.closest_cm.is_some()) {
        return Vec::new();
    }
    recipes
        .iter()
        .map(|r| {
            let levels = LEVELS
                .iter()
                .map(|l| {
                    let d = episodes
                        .clone()
                        .filter(|e| e.level == *l && r.runs.contains(&e.policy))
                        .filter_map(|e| e.closest_cm)
                        .collect();
                    ReachCell::new(d)
                })
                .collect();
            ReachRow { recipe: r.clone(), levels }
        })
        .collect()
}

/// Reaching on one task of one level, per recipe: where the level's cells come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReachTaskRow {
    /// Level.
    pub level: String,
    /// Task.
    pub task: String,
    /// One cell per recipe, in `recipes` order.
    pub cells: Vec<ReachCell>,
}

/// [`rows`] broken down by task: a row per (level, task) with measured episodes, in level
/// then task order.
pub fn by_task<'a>(recipes: &[Recipe], episodes: impl Iterator<Item = &'a EpisodeRecord>) -> Vec<ReachTaskRow> {
    let mut distances: BTreeMap<(usize, &str), Vec<Vec<f64>>> = BTreeMap::new();
    for e in episodes {
        let (Some(d), Some(r)) = (e.closest_cm, recipes.iter().position(|r| r.runs.contains(&e.policy))) else {
            continue;
        };
        let level = LEVELS.iter().position(|l| *l == e.level).unwrap_or(LEVELS.len());
        distances.entry((level, &e.task)).or_insert_with(|| vec![Vec::new(); recipes.len()])[r].push(d);
    }
    distances
        .into_iter()
        .map(|((level, task), cells)| ReachTaskRow {
            level: LEVELS.get(level).map_or("other", |l| l).to_string(),
            task: task.to_string(),
            cells: cells.into_iter().map(ReachCell::new).collect(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cell_counts_the_episodes_within_reach_and_their_median() {
        let c = ReachCell::new(vec![10.0, 1.0, 2.9, 3.0, 7.5]);
        assert_eq!((c.reached.successes, c.reached.episodes), (3, 5), "3.0 cm is within reach");
        assert_eq!(c.median_cm, Some(3.0));
        assert_eq!(ReachCell::new(vec![4.0, 1.0, 2.0, 8.0]).median_cm, Some(3.0), "even: mean of the middle two");
        let none = ReachCell::new(Vec::new());
        assert_eq!((none.median_cm, none.reached.episodes, none.text()), (None, 0, "-".to_string()));
    }

    #[test]
    fn rows_pool_a_recipes_runs_and_skip_unmeasured_records() {
        use super::super::fixtures::episode;
        use protocol::records::EndReason;
        let at = |policy: &str, level: &str, seed: u64, cm: Option<f64>| {
            let mut e = episode(policy, level, "t", seed, EndReason::StepLimit);
            e.closest_cm = cm;
            e
        };
        let recipe = |name: &str, runs: &[&str]| Recipe {
            name: name.into(),
            variant: "gen2act".into(),
            runs: runs.iter().map(|r| r.to_string()).collect(),
            seeds: vec![],
            settings: vec![],
        };
        let recipes = [recipe("g", &["g", "g-seed1"]), recipe("r", &["r"])];
        let unmeasured = [at("g", "MTG", 1, None), at("r", "MTG", 1, None)];
        assert!(rows(&recipes, unmeasured.iter()).is_empty(), "no table without a measured episode");
        let eps = [
            at("g", "MTG", 1, Some(2.0)),
            at("g-seed1", "MTG", 1, Some(9.0)),
            at("g", "MTG", 2, None),
            at("r", "MTG", 1, Some(12.0)),
            at("r", "G", 1, Some(1.0)),
        ];
        let r = rows(&recipes, eps.iter());
        let mtg = LEVELS.iter().position(|l| *l == "MTG").expect("MTG");
        let g = &r[0].levels[mtg];
        assert_eq!((g.reached.successes, g.reached.episodes, g.median_cm), (1, 2, Some(5.5)), "both runs pooled");
        assert_eq!(r[1].levels[mtg].reached.successes, 0);
        assert_eq!(r[1].levels[0].median_cm, None, "MG: no episodes");
        let t = by_task(&recipes, eps.iter());
        let rows: Vec<(&str, &str)> = t.iter().map(|r| (r.level.as_str(), r.task.as_str())).collect();
        assert_eq!(rows, [("G", "t"), ("MTG", "t")], "level order, measured rows only");
        assert_eq!(t[1].cells[0], r[0].levels[mtg], "one task: the level's cell");
        assert_eq!(t[0].cells[0].median_cm, None, "G: no episodes of g");
    }
}
