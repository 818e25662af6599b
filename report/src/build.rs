//! Building a [`Report`] from eval and chain records: the policies and their order, the
//! tables' rows, pooling by recipe, paired comparisons, failures, timing, previews.

use std::collections::{BTreeMap, BTreeSet};

use protocol::records::{ChainShard, EvalShard, PolicyInfo};

use crate::*;

/// The first record of every (policy, level, task or activity, seed) in `lists`, in their
/// order, as lists of the same shape; how many others there were, and the keys of those whose
/// `outcome` differs from the kept record's, added to `differing`.
fn first_records<'a, E, O>(
    lists: impl IntoIterator<Item = &'a [E]>,
    outcome: impl Fn(&E) -> O,
    differing: &mut Vec<String>,
) -> (Vec<Vec<E>>, u64)
where
    E: paired::Pairable + Clone + 'a,
    O: PartialEq,
{
    let mut first: BTreeMap<paired::EpisodeKey, O> = BTreeMap::new();
    let mut left_out = 0;
    let mut kept = Vec::new();
    for list in lists {
        let mut records = Vec::with_capacity(list.len());
        for e in list {
            let key = e.key();
            match first.get(&key) {
                None => {
                    first.insert(key, outcome(e));
                    records.push(e.clone());
                }
                Some(counted) => {
                    left_out += 1;
                    if *counted != outcome(e) {
                        let (policy, level, what, seed) = key;
                        differing.push(format!("{policy} {level}/{what}/{seed}"));
                    }
                }
            }
        }
        kept.push(records);
    }
    (kept, left_out)
}

/// The shards with every repeated episode record left out (the first one of each policy,
/// level, task or activity and seed kept, in the shards' order), and what was left out.
fn without_repeats(shards: &[EvalShard], chains: &[ChainShard]) -> (Vec<EvalShard>, Vec<ChainShard>, Repeats) {
    let mut repeats = Repeats::default();
    let (episodes, left_out) = first_records(
        shards.iter().map(|s| s.episodes.as_slice()),
        |e| (e.success, e.video_digest.clone()),
        &mut repeats.differing,
    );
    repeats.episodes = left_out;
    let kept = shards.iter().zip(episodes).map(|(s, episodes)| EvalShard { episodes, ..s.clone() }).collect();
    // A chain ends where it ends: how many steps succeeded, and each step's outcome.
    let (chain_episodes, left_out) = first_records(
        chains.iter().map(|c| c.episodes.as_slice()),
        |e| (e.completed, e.steps.iter().map(|s| (s.success, s.steps)).collect::<Vec<_>>()),
        &mut repeats.differing,
    );
    repeats.chains = left_out;
    let kept_chains =
        chains.iter().zip(chain_episodes).map(|(c, episodes)| ChainShard { episodes, ..c.clone() }).collect();
    (kept, kept_chains, repeats)
}

const ORDER: [&str; 5] = ["rt1", "rt1-gc", "vid2robot", "gen2act-notrack", "gen2act"];

fn cotrained(p: &PolicyInfo) -> bool {
    p.mixture.iter().any(|m| m.source == "teleop")
}

impl Report {
    /// Aggregates eval and chain shards. Records of a policy that no shard describes are
    /// refused.
    pub fn from_shards(pipeline: &str, shards: &[EvalShard], chains: &[ChainShard]) -> Result<Self, String> {
        let (policies, generators) = policies_of(shards, chains)?;
        // What the rollouts cost counts every record; everything else each episode once.
        let every_rollout = shards;
        let (kept, kept_chains, repeats) = without_repeats(shards, chains);
        let (shards, chains) = (kept.as_slice(), kept_chains.as_slice());
        let mut episodes = 0;
        for e in shards.iter().flat_map(|s| &s.episodes) {
            if !policies.iter().any(|p| p.policy == e.policy) {
                return Err(format!("an episode of `{}` has no policy record", e.policy));
            }
            episodes += 1;
        }
        let by_task = task_rows(&policies, shards);
        // Table 1's cells are the sums of the level's task rows.
        let row = |(k, p): (usize, &PolicyInfo)| {
            let levels: Vec<Cell> = LEVELS
                .iter()
                .map(|l| {
                    let (s, n) = by_task
                        .iter()
                        .filter(|t| t.level == *l)
                        .fold((0, 0), |(s, n), t| (s + t.cells[k].successes, n + t.cells[k].episodes));
                    Cell::new(s, n)
                })
                .collect();
            let average = Cell::average(&levels);
            Row { policy: p.policy.clone(), variant: p.variant.clone(), cotrained: cotrained(p), levels, average }
        };
        let table1: Vec<Row> = policies.iter().enumerate().map(row).collect();
        let recipes = paired::recipes(&policies);
        let pooled = paired::pooled(&recipes, &table1);
        let all_episodes = || shards.iter().flat_map(|s| &s.episodes);
        let chain_done = |e: &protocol::records::ChainRecord| Some(e.completed as usize == e.steps.len());
        // Every pair once; the Gen2Act comparisons shown by default are a subset of them.
        let every = [
            paired::every_comparison(&recipes, all_episodes(), |e| Some(e.success)),
            paired::every_comparison(&recipes, all_episodes(), reach::reached),
            paired::every_comparison(&recipes, chains.iter().flat_map(|c| &c.episodes), chain_done),
        ];
        let mut paired = paired::gen2act_family(&recipes, &every[0]);
        let paired_tests = paired::holm(&mut paired);
        let reach = reach::rows(&recipes, all_episodes());
        let reach_by_task = reach::by_task(&recipes, all_episodes());
        let mut paired_reach = paired::gen2act_family(&recipes, &every[1]);
        let paired_reach_tests = paired::holm(&mut paired_reach);
        let mut paired_chains = paired::gen2act_family(&recipes, &every[2]);
        let paired_chains_tests = paired::holm(&mut paired_chains);
        let both_ways =
            |v: &str| [false, true].iter().all(|c| table1.iter().any(|r| r.variant == v && r.cotrained == *c));
        let table3: Vec<Row> =
            table1.iter().filter(|r| r.variant == "gen2act" || both_ways(&r.variant)).cloned().collect();
        let failures = failure_rows(shards, &policies);
        let words = word_rows(shards);
        let twins = twin_rows(shards, &policies);
        let timing = timing_of(every_rollout);
        let (table2, planners) = chain_rows(&policies, chains)?;
        let table2_pooled = chain_pooled(&recipes, &policies, chains, &table2);
        let matched = matched_of(shards);
        let previews = previews_of(pipeline, shards, chains);
        Ok(Report {
            pipeline: pipeline.into(),
            generators,
            policies,
            table1,
            by_task,
            table3,
            failures,
            words,
            twins,
            episodes,
            timing,
            table2,
            table2_pooled,
            planners,
            previews,
            matched,
            repeats,
            pooled,
            paired,
            paired_tests,
            compared: Vec::new(),
            reach,
            reach_by_task,
            paired_reach,
            paired_reach_tests,
            paired_chains,
            paired_chains_tests,
            every,
        })
    }

    /// Narrows the paired comparisons to `pairs` (policy names, any run of a recipe, either
    /// order) and adjusts their p-values by Holm's method over these alone: the comparisons
    /// chosen before looking are the family, not every pair the report could make. A pair
    /// the report has no comparison of is refused with the ones it has.
    pub fn compare(&mut self, pairs: &[(String, String)]) -> Result<(), String> {
        if pairs.is_empty() {
            return Ok(());
        }
        let has = |r: &paired::Recipe, name: &str| r.runs.iter().any(|p| p == name);
        let pairs_with = |rows: &[PairedRow], a: &str, b: &str| -> Option<PairedRow> {
            rows.iter()
                .find(|r| (has(&r.first, a) && has(&r.second, b)) || (has(&r.first, b) && has(&r.second, a)))
                .cloned()
        };
        // Any other two policies evaluated on the same episodes, in the order asked.
        let ordered = |rows: &[PairedRow], a: &str, b: &str| -> Option<PairedRow> {
            rows.iter().find(|r| has(&r.first, a) && has(&r.second, b)).cloned()
        };
        let (mut kept, mut kept_reach, mut kept_chains) = (Vec::new(), Vec::new(), Vec::new());
        for (a, b) in pairs {
            let mut row = pairs_with(&self.paired, a, b);
            let mut reach_row = pairs_with(&self.paired_reach, a, b);
            let mut chain_row = pairs_with(&self.paired_chains, a, b);
            if row.is_none() && chain_row.is_none() {
                row = ordered(&self.every[0], a, b);
                reach_row = ordered(&self.every[1], a, b);
                chain_row = ordered(&self.every[2], a, b);
            }
            if row.is_none() && chain_row.is_none() {
                let known: Vec<String> = self
                    .paired
                    .iter()
                    .chain(&self.paired_chains)
                    .map(|r| format!("{}:{}", r.first.name, r.second.name))
                    .fold(Vec::new(), |mut v, k| {
                        if !v.contains(&k) {
                            v.push(k);
                        }
                        v
                    });
                return Err(format!(
                    "no paired comparison of `{a}` and `{b}` in the report of `{}`: a comparison pairs two policies evaluated on the same episodes (name them as the report does); the report's Gen2Act comparisons are {}",
                    self.pipeline,
                    if known.is_empty() { "none".to_string() } else { known.join(", ") }
                ));
            }
            if let Some(row) = row.filter(|r| !kept.contains(r)) {
                kept.push(row);
            }
            if let Some(row) = reach_row.filter(|r| !kept_reach.contains(r)) {
                kept_reach.push(row);
            }
            if let Some(row) = chain_row.filter(|r| !kept_chains.contains(r)) {
                kept_chains.push(row);
            }
        }
        self.paired = kept;
        self.paired_tests = paired::holm(&mut self.paired);
        self.paired_reach = kept_reach;
        self.paired_reach_tests = paired::holm(&mut self.paired_reach);
        self.paired_chains = kept_chains;
        self.paired_chains_tests = paired::holm(&mut self.paired_chains);
        self.compared = pairs.to_vec();
        Ok(())
    }
}

/// A task's row and, per policy, the action digests its episodes took.
type RowDigests<'a> = (TaskRow, Vec<BTreeSet<&'a str>>);

/// Table 1 broken down by task: one row per (level, task) that has episodes.
fn task_rows(policies: &[PolicyInfo], shards: &[EvalShard]) -> Vec<TaskRow> {
    let mut rows: BTreeMap<(usize, String), RowDigests<'_>> = BTreeMap::new();
    for e in shards.iter().flat_map(|s| &s.episodes) {
        let Some(k) = policies.iter().position(|p| p.policy == e.policy) else { continue };
        let level = LEVELS.iter().position(|l| *l == e.level).unwrap_or(LEVELS.len());
        let (row, digests) = rows.entry((level, e.task.clone())).or_insert_with(|| {
            let row = TaskRow {
                level: e.level.clone(),
                task: e.task.clone(),
                cells: vec![Cell::default(); policies.len()],
                ends: vec![BTreeMap::new(); policies.len()],
                distinct: vec![(0, 0); policies.len()],
            };
            (row, vec![BTreeSet::new(); policies.len()])
        });
        let c = &row.cells[k];
        row.cells[k] = Cell::new(c.successes + u64::from(e.success), c.episodes + 1);
        *row.ends[k].entry(e.reason.as_str().to_string()).or_default() += 1;
        if !e.actions_digest.is_empty() {
            digests[k].insert(&e.actions_digest);
            row.distinct[k].1 += 1;
        }
    }
    rows.into_values()
        .map(|(mut row, digests)| {
            if row.distinct.iter().all(|&(_, n)| n == 0) {
                row.distinct.clear();
            }
            for (d, seen) in row.distinct.iter_mut().zip(&digests) {
                d.0 = seen.len() as u64;
            }
            row
        })
        .collect()
}

/// Table 2's rows: for every activity (in the order the chain shards planned them) and
/// policy (in Table 1's order), success up to each step.
fn chain_rows(policies: &[PolicyInfo], chains: &[ChainShard]) -> Result<(Vec<ChainRow>, Vec<String>), String> {
    let mut activities: Vec<&protocol::records::PlannedActivity> = Vec::new();
    let mut planners: Vec<String> = Vec::new();
    for c in chains {
        for a in &c.activities {
            match activities.iter().find(|b| b.name == a.name) {
                Some(b) if b.steps != a.steps => {
                    return Err(format!(
                        "activity `{}` was planned as {:?} in one chain task and {:?} in another; a report compares one plan",
                        a.name, b.steps, a.steps
                    ));
                }
                Some(_) => {}
                None => activities.push(a),
            }
        }
        if !planners.contains(&c.planner) {
            planners.push(c.planner.clone());
        }
    }
    let mut rows = Vec::new();
    for a in activities {
        for p in policies {
            let runs: Vec<&protocol::records::ChainRecord> = chains
                .iter()
                .flat_map(|c| &c.episodes)
                .filter(|e| e.activity == a.name && e.policy == p.policy)
                .collect();
            if runs.is_empty() {
                continue;
            }
            rows.push(chain_row(a.name.clone(), a.level.to_string(), &a.steps, p, &runs));
        }
    }
    Ok((rows, planners))
}

/// One row of Table 2 over `runs`, the chain episodes of one activity.
fn chain_row(
    activity: String,
    level: String,
    steps: &[String],
    p: &PolicyInfo,
    runs: &[&protocol::records::ChainRecord],
) -> ChainRow {
    let n = runs.len() as u64;
    let up_to = (0..steps.len())
        .map(|i| Cell::new(runs.iter().filter(|e| e.completed as usize > i).count() as u64, n))
        .collect();
    ChainRow {
        activity,
        level,
        steps: steps.to_vec(),
        policy: p.policy.clone(),
        variant: p.variant.clone(),
        up_to,
        reached: reach::chain_steps(runs, steps.len()),
        runs: Vec::new(),
        broke: broke_at(runs, steps.len()),
    }
}

/// For each of `steps` steps, the chain episodes that broke there (their first failed step)
/// and of those the ones whose step video was implausible.
fn broke_at(runs: &[&protocol::records::ChainRecord], steps: usize) -> Vec<(u64, u64)> {
    let mut out = vec![(0, 0); steps];
    for e in runs {
        if let Some(i) = e.steps.iter().position(|s| !s.success).filter(|i| *i < steps) {
            out[i].0 += 1;
            out[i].1 += u64::from(!e.steps[i].plausibility.is_plausible());
        }
    }
    out
}

/// Table 2 by recipe: for each activity (in Table 2's order), a row per recipe over its runs'
/// episodes together (a recipe of one run: that policy's row). Empty where no recipe has
/// more than one run.
fn chain_pooled(
    recipes: &[paired::Recipe],
    policies: &[PolicyInfo],
    chains: &[ChainShard],
    table2: &[ChainRow],
) -> Vec<ChainRow> {
    let mut out = Vec::new();
    let mut activities: Vec<&ChainRow> = Vec::new();
    for r in table2 {
        if !activities.iter().any(|a| a.activity == r.activity) {
            activities.push(r);
        }
    }
    let info = |name: &str| policies.iter().find(|p| p.policy == name);
    for a in activities {
        for recipe in recipes {
            let runs: Vec<&String> = recipe
                .runs
                .iter()
                .filter(|p| table2.iter().any(|r| r.activity == a.activity && r.policy == **p))
                .collect();
            let Some(first) = runs.first().and_then(|p| info(p)) else { continue };
            let episodes: Vec<&protocol::records::ChainRecord> = chains
                .iter()
                .flat_map(|c| &c.episodes)
                .filter(|e| e.activity == a.activity && runs.contains(&&e.policy))
                .collect();
            let mut row = chain_row(a.activity.clone(), a.level.clone(), &a.steps, first, &episodes);
            if runs.len() > 1 {
                row.runs = runs.into_iter().cloned().collect();
            }
            out.push(row);
        }
    }
    if out.iter().all(|r| r.runs.is_empty()) {
        out.clear();
    }
    out
}

/// The policies of every shard, each once and in Table 1's order, and the videos'
/// generators; an error where one policy name has two checkpoints.
fn policies_of(shards: &[EvalShard], chains: &[ChainShard]) -> Result<(Vec<PolicyInfo>, Vec<String>), String> {
    let mut policies: Vec<PolicyInfo> = Vec::new();
    let mut generators: Vec<String> = Vec::new();
    let described =
        shards.iter().map(|s| (&s.policies, &s.generator)).chain(chains.iter().map(|c| (&c.policies, &c.generator)));
    for (shard_policies, generator) in described {
        for p in shard_policies {
            match policies.iter().find(|q| q.policy == p.policy) {
                Some(q) if q != p => {
                    return Err(format!(
                        "policy `{}` has two checkpoints ({} and {}); report one revision of the pipeline",
                        p.policy, q.checkpoint, p.checkpoint
                    ));
                }
                Some(_) => {}
                None => policies.push(p.clone()),
            }
        }
        if !generators.contains(generator) {
            generators.push(generator.clone());
        }
    }
    policies.sort_by_key(|p| {
        (ORDER.iter().position(|v| *v == p.variant).unwrap_or(ORDER.len()), cotrained(p), p.policy.clone())
    });
    Ok((policies, generators))
}

/// The failure analysis of every policy, by level (the levels it ran, in Table 1's order). A
/// language-conditioned policy's failures are never put down to the video it does not see.
fn failure_rows(shards: &[EvalShard], policies: &[PolicyInfo]) -> Vec<FailureRow> {
    let mut rows = Vec::new();
    for p in policies {
        for l in LEVELS {
            let mut f = FailureRow {
                policy: p.policy.clone(),
                variant: p.variant.clone(),
                level: l.to_string(),
                ..Default::default()
            };
            // RT1 reads the instruction, never the video: a bad video is not why it failed.
            let sees_video = p.variant != "rt1";
            for e in shards.iter().flat_map(|s| &s.episodes).filter(|e| e.level == l && e.policy == p.policy) {
                f.episodes += 1;
                let plausible = !sees_video || e.plausibility.is_plausible();
                match (e.success, plausible) {
                    (false, true) => {
                        f.failures += 1;
                        f.failures_plausible += 1;
                        match e.grasped {
                            Some(false) => f.failed_grasp += 1,
                            Some(true) => f.failed_after_grasp += 1,
                            None => {}
                        }
                    }
                    (false, false) => {
                        f.failures += 1;
                        f.failures_implausible += 1;
                    }
                    (true, false) => f.successes_implausible += 1,
                    (true, true) => {}
                }
            }
            if f.episodes > 0 {
                rows.push(f);
            }
        }
    }
    rows
}

/// Each policy's success by level with and without the target's twin in the scene (levels
/// with a record that says, in Table 1's order).
fn twin_rows(shards: &[EvalShard], policies: &[PolicyInfo]) -> Vec<TwinRow> {
    let mut rows = Vec::new();
    for p in policies {
        for l in LEVELS {
            let mut counts = [(0, 0); 2];
            for e in shards.iter().flat_map(|s| &s.episodes).filter(|e| e.level == l && e.policy == p.policy) {
                if let Some(twin) = e.twin {
                    let c = &mut counts[usize::from(twin)];
                    c.0 += u64::from(e.success);
                    c.1 += 1;
                }
            }
            if counts[1].1 > 0 {
                rows.push(TwinRow {
                    policy: p.policy.clone(),
                    variant: p.variant.clone(),
                    level: l.to_string(),
                    with_twin: Cell::new(counts[1].0, counts[1].1),
                    without: Cell::new(counts[0].0, counts[0].1),
                });
            }
        }
    }
    rows
}

/// Per OTG and MTG task, whether its episodes' instructions use only words of the training
/// instructions: from the language policy's records where there is one (each record's new
/// words are against its own policy's training instructions), each (task, seed) once.
fn word_rows(shards: &[EvalShard]) -> Vec<WordsRow> {
    let all: Vec<&protocol::records::EpisodeRecord> = shards.iter().flat_map(|s| &s.episodes).collect();
    let language = all.iter().any(|e| e.variant == "rt1");
    let mut seen = std::collections::BTreeSet::new();
    let mut rows: Vec<WordsRow> = Vec::new();
    for l in ["OTG", "MTG"] {
        for e in all.iter().filter(|e| e.level == l && (!language || e.variant == "rt1")) {
            if !seen.insert((e.level.as_str(), e.task.as_str(), e.seed)) {
                continue;
            }
            let row = match rows.iter_mut().find(|r| r.level == e.level && r.task == e.task) {
                Some(r) => r,
                None => {
                    rows.push(WordsRow { level: e.level.clone(), task: e.task.clone(), ..Default::default() });
                    rows.last_mut().expect("just pushed")
                }
            };
            row.episodes += 1;
            if e.new_words.is_empty() {
                row.all_seen += 1;
            }
            for w in &e.new_words {
                if !row.new_words.contains(w) {
                    row.new_words.push(w.clone());
                }
            }
        }
    }
    rows.iter_mut().for_each(|r| r.new_words.sort());
    rows
}

/// Where the time of every rollout went (repeats counted: they ran).
fn timing_of(every_rollout: &[EvalShard]) -> Timing {
    let all: Vec<&protocol::records::EpisodeRecord> = every_rollout.iter().flat_map(|s| &s.episodes).collect();
    let wall: f64 = all.iter().map(|e| e.wall_s).sum();
    let share = |f: fn(&protocol::records::EpisodeRecord) -> f64| {
        if wall > 0.0 { all.iter().map(|e| f(e)).sum::<f64>() / wall } else { 0.0 }
    };
    let (physics, render, inference) = (share(|e| e.physics_s), share(|e| e.render_s), share(|e| e.inference_s));
    Timing {
        wall_s: wall,
        episodes_per_hour_per_core: if wall > 0.0 { all.len() as f64 * 3600.0 / wall } else { 0.0 },
        physics,
        render,
        inference,
        other: (1.0 - physics - render - inference).max(0.0),
        outside_rollouts: None,
    }
}

/// The (level, task, seed) episodes on which every policy saw one video, and the others.
fn matched_of(shards: &[EvalShard]) -> Matched {
    let mut videos: BTreeMap<String, Vec<&str>> = BTreeMap::new();
    for e in shards.iter().flat_map(|s| &s.episodes) {
        let seen = videos.entry(format!("{}/{}/{}", e.level, e.task, e.seed)).or_default();
        if !seen.contains(&e.video_digest.as_str()) {
            seen.push(&e.video_digest);
        }
    }
    let mut matched = Matched::default();
    for (episode, digests) in videos {
        if digests.len() == 1 && !digests[0].is_empty() {
            matched.episodes += 1;
        } else {
            matched.mismatched.push(episode);
        }
    }
    matched
}

/// A name from a worker-written record as part of a file name: anything but letters, digits,
/// `-` and `_` becomes `_`, so no record can name a file outside the report's folder.
fn file_part(name: &str) -> String {
    let part: String = name.chars().map(|c| if protocol::ids::is_name_char(c) { c } else { '_' }).collect();
    if part.is_empty() { "_".into() } else { part }
}

/// Every episode and chain with a preview, with the file the report writes it to.
fn previews_of(pipeline: &str, shards: &[EvalShard], chains: &[ChainShard]) -> Vec<Preview> {
    let mut previews: Vec<Preview> = Vec::new();
    for e in shards.iter().flat_map(|s| &s.episodes) {
        if let Some(id) = &e.preview {
            previews.push(Preview {
                policy: e.policy.clone(),
                what: e.task.clone(),
                level: e.level.clone(),
                seed: e.seed,
                success: e.success,
                artifact: id.clone(),
                file: format!(
                    "previews/{}/{}-{}-{}-{}.png",
                    file_part(pipeline),
                    file_part(&e.policy),
                    file_part(&e.level),
                    file_part(&e.task),
                    e.seed
                ),
            });
        }
    }
    for e in chains.iter().flat_map(|c| &c.episodes) {
        if let Some(id) = &e.preview {
            previews.push(Preview {
                policy: e.policy.clone(),
                what: e.activity.clone(),
                level: e.level.clone(),
                seed: e.seed,
                success: e.completed as usize == e.steps.len(),
                artifact: id.clone(),
                file: format!(
                    "previews/{}/chain-{}-{}-{}.png",
                    file_part(pipeline),
                    file_part(&e.policy),
                    file_part(&e.activity),
                    e.seed
                ),
            });
        }
    }
    previews
}

#[cfg(test)]
mod tests {
    use super::file_part;

    #[test]
    fn a_record_cannot_name_a_preview_file_outside_the_reports_folder() {
        for evil in ["../../etc/passwd", "/abs", "a/../../b", "..", "", "x\0y"] {
            let file = format!("previews/p/{}-G-t-1.png", file_part(evil));
            let path = std::path::Path::new(&file);
            assert!(
                path.components().all(|c| matches!(c, std::path::Component::Normal(_)))
                    && path.components().count() == 3,
                "{evil:?} gave {file}"
            );
        }
        assert_eq!(file_part("rt1-gc"), "rt1-gc", "the names real records use are kept");
        assert_eq!(file_part("push_block"), "push_block");
    }
}
