//! The report as markdown, and Table 1's rows as text (the markdown and the dashboard read
//! the same [`RowText`]).

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::*;

/// A table's header row: its first column's name, then the levels and their average.
fn md_header(s: &mut String, first: &str) {
    let _ = writeln!(s, "| {first} | MG | G | OTG | MTG | Avg |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
}

/// A row of a table by level, labelled.
fn md_line(s: &mut String, r: &Row, label: String) {
    let l = RowText::of(r, label);
    let _ = writeln!(s, "| {} | {} | {} |", l.label, l.cells.join(" | "), l.average);
}

/// A row of a table as its cells read: what the markdown report prints and the web dashboard
/// shows, from one function, so that the two cannot disagree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RowText {
    /// The policy's stage.
    pub policy: String,
    /// The row's label (the variant's name and the policy's).
    pub label: String,
    /// One cell a level, in [`LEVELS`] order: successes/episodes (rate [95% Wilson interval]).
    pub cells: Vec<String>,
    /// The mean of the level rates, with the pooled counts.
    pub average: String,
}

impl RowText {
    fn of(r: &Row, label: String) -> Self {
        let a = &r.average;
        RowText {
            policy: r.policy.clone(),
            label,
            cells: r.levels.iter().map(Cell::text).collect(),
            average: format!("{:.0}% ({}/{})", 100.0 * a.rate, a.successes, a.episodes),
        }
    }
}

impl Report {
    /// Table 1 as its cells read (see [`RowText`]).
    pub fn table1_text(&self) -> Vec<RowText> {
        self.table1.iter().map(|r| RowText::of(r, format!("{} (`{}`)", label(&r.variant), r.policy))).collect()
    }

    /// The report as Markdown.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        self.md_intro(&mut s);
        self.md_table1(&mut s);
        self.md_paired_and_reach(&mut s);
        self.md_tables_by_task_3_and_2(&mut s);
        self.md_failures(&mut s);
        self.md_twins(&mut s);
        self.md_cost_previews_provenance(&mut s);
        s
    }

    /// The title, what the cells are, the matched comparisons and the records left out.
    fn md_intro(&self, s: &mut String) {
        let _ = writeln!(s, "# Evaluation of `{}`\n", self.pipeline);
        let _ = writeln!(
            s,
            "{} episodes; cells are successes/episodes (rate [95% Wilson interval]); Avg is the mean of the level rates.\n",
            self.episodes
        );
        let _ = writeln!(
            s,
            "Matched comparisons: on {} of {} (level, task, seed) episodes every policy saw the same generated video{}.\n",
            self.matched.episodes,
            self.matched.episodes + self.matched.mismatched.len() as u64,
            if self.matched.mismatched.is_empty() {
                String::new()
            } else {
                format!(" (not on {})", self.matched.mismatched.join(", "))
            }
        );
        if self.repeats.episodes > 0 || self.repeats.chains > 0 {
            let mut what = Vec::new();
            if self.repeats.episodes > 0 {
                what.push(format!(
                    "{} episode records that repeat an episode already counted (the same policy, level, task and seed in another eval stage)",
                    self.repeats.episodes
                ));
            }
            if self.repeats.chains > 0 {
                what.push(format!(
                    "{} chain records that repeat a chain already counted (the same policy, level, activity and seed in another chain stage)",
                    self.repeats.chains
                ));
            }
            let _ = writeln!(
                s,
                "Left out: {}; {}.\n",
                what.join(" and "),
                if self.repeats.differing.is_empty() {
                    "each ended as the counted one did".to_string()
                } else {
                    format!(
                        "{} of them ended otherwise or saw another video: {}",
                        self.repeats.differing.len(),
                        self.repeats.differing.join(", ")
                    )
                }
            );
        }
    }

    /// Table 1, and Table 1 pooled over training runs.
    fn md_table1(&self, s: &mut String) {
        let _ = writeln!(s, "## Table 1: success by generalization level\n");
        md_header(s, "policy");
        for l in self.table1_text() {
            let _ = writeln!(s, "| {} | {} | {} |", l.label, l.cells.join(" | "), l.average);
        }
        if !self.pooled.is_empty() {
            let _ = writeln!(s, "\n## Table 1 pooled over training runs\n");
            let _ = writeln!(
                s,
                "Policies trained alike but for their seed, their episodes summed (the interval counts episodes, not runs); after each cell, the lowest and highest of the runs' own rates; each run's own average follows the pooled one.\n"
            );
            md_header(s, "recipe (runs)");
            for r in &self.pooled {
                let cells: Vec<String> = r
                    .levels
                    .iter()
                    .zip(r.run_ranges.iter().chain(std::iter::repeat(&None)))
                    .map(|(c, range)| match range {
                        Some([lo, hi]) if c.episodes > 0 => {
                            let (lo, hi) = (format!("{:.0}", 100.0 * lo), format!("{:.0}", 100.0 * hi));
                            if lo == hi {
                                format!("{} runs {lo}", c.text())
                            } else {
                                format!("{} runs {lo}-{hi}", c.text())
                            }
                        }
                        _ => c.text(),
                    })
                    .collect();
                let runs: Vec<String> = r.run_averages.iter().map(|a| format!("{:.0}%", 100.0 * a)).collect();
                let _ = writeln!(
                    s,
                    "| {} (`{}`) | {} | {:.0}% ({}/{}; runs {}) |",
                    r.recipe.label(),
                    r.recipe.runs.join("`, `"),
                    cells.join(" | "),
                    100.0 * r.average.rate,
                    r.average.successes,
                    r.average.episodes,
                    runs.join(", ")
                );
            }
        }
    }

    /// The paired comparisons, and reaching the task's start point with its own.
    fn md_paired_and_reach(&self, s: &mut String) {
        if !self.paired.is_empty() {
            let _ = writeln!(s, "\n## Paired comparisons\n");
            let _ = writeln!(
                s,
                "Over the episodes both policies ran (same scene, same generated video): the difference in success rate in points, the pairs only the first / only the second succeeded on, and McNemar's exact two-sided p. Recipes with several runs are paired run by run: runs of the same training seed together, the others by rank in seed order. `*`: still below 0.05 after Holm's correction over the table's {tests} tests (its cells with discordant pairs; the JSON's `holm`){chosen}; a p below 0.05 without it can be chance among so many.\n",
                tests = self.paired_tests,
                chosen = if self.compared.is_empty() {
                    String::new()
                } else {
                    ", the comparisons chosen with `--compare`".to_string()
                }
            );
            paired_table(s, &self.paired);
        }
        if !self.reach.is_empty() {
            let _ = writeln!(s, "\n## Reaching the task's start point\n");
            let _ = writeln!(
                s,
                "Episodes whose grip centre came within {REACH_CM} cm of where the task's motion starts (where the expert and the generated video's hand go first: the grasp, the handle, the button...), of the episodes that measured it, and the median closest approach; each recipe's runs pooled. Reaching is not success, and some tasks succeed without it (a drawer pushed shut from elsewhere on its panel); where success is rare it says whether the policy went where the video went.\n"
            );
            let _ = writeln!(s, "| recipe (runs) | MG | G | OTG | MTG | all |");
            let _ = writeln!(s, "|---|---|---|---|---|---|");
            for r in &self.reach {
                let cells: Vec<String> = r.levels.iter().map(ReachCell::text).collect();
                let (k, n) =
                    r.levels.iter().fold((0, 0), |(k, n), c| (k + c.reached.successes, n + c.reached.episodes));
                let _ = writeln!(
                    s,
                    "| {} (`{}`) | {} | {} |",
                    r.recipe.label(),
                    r.recipe.runs.join("`, `"),
                    cells.join(" | "),
                    if n == 0 { "-".to_string() } else { format!("{k}/{n}") }
                );
            }
        }
        if !self.reach_by_task.is_empty() {
            let names = self.reach.iter().map(|r| r.recipe.name.as_str());
            let rows = self.reach_by_task.iter().map(|r| (&r.level, &r.task, r.cells.iter().map(ReachCell::text)));
            by_task_table(s, "\n### Reaching by task\n", names, rows);
        }
        if !self.paired_reach.is_empty() {
            let _ = writeln!(s, "\n## Paired comparisons of reaching\n");
            let _ = writeln!(
                s,
                "As the paired comparisons above, with reaching the start point as the outcome; `*`: below 0.05 after Holm's correction over this table's {} tests, a family of its own.\n",
                self.paired_reach_tests
            );
            paired_table(s, &self.paired_reach);
        }
    }

    /// Success by task, Table 3 and Table 2 with its pooled rows, paired chains and reaching.
    fn md_tables_by_task_3_and_2(&self, s: &mut String) {
        if !self.by_task.is_empty() {
            let names = self.policies.iter().map(|p| p.policy.as_str());
            let rows = self.by_task.iter().map(|r| (&r.level, &r.task, r.cells.iter().map(Cell::text)));
            by_task_table(s, "\n## Success by task\n", names, rows);
        }
        if self.by_task.iter().any(|r| !r.distinct.is_empty()) {
            let names = self.policies.iter().map(|p| p.policy.as_str());
            let rows = self.by_task.iter().map(|r| {
                let cells = (0..self.policies.len()).map(|k| match r.distinct.get(k) {
                    Some(&(d, n)) if n > 0 => format!("{d}/{n}"),
                    _ => "-".to_string(),
                });
                (&r.level, &r.task, cells)
            });
            by_task_table(
                s,
                "\n### Distinct action sequences by task\n\nOf each policy's episodes of a task, how many different action sequences they took. Every episode is a scene of its own (placements, colours, light), so a policy that acts on what it sees takes about one sequence an episode; far fewer means it replays a few trajectories whatever the scene holds, and its successes are where those happen to work.\n",
                names,
                rows,
            );
        }
        if !self.table3.is_empty() {
            let _ = writeln!(s, "\n## Table 3: co-training with teleop demos\n");
            md_header(s, "policy");
            for r in &self.table3 {
                let on = if r.cotrained { "on" } else { "off" };
                md_line(s, r, format!("{}, co-training {on} (`{}`)", label(&r.variant), r.policy));
            }
        }
        if !self.table2.is_empty() {
            let _ = writeln!(s, "\n## Table 2: long-horizon chains (success up to each step)\n");
            let _ = writeln!(s, "Plans: {}.", self.planners.join(", "));
            chain_tables(s, &self.table2, |r| r.up_to.iter().map(Cell::text).collect());
            if !self.table2_pooled.is_empty() {
                let _ = writeln!(
                    s,
                    "\n### Table 2 pooled over training runs\n\nPolicies trained alike but for their seed, their chain episodes summed (a recipe of one run as above)."
                );
                chain_tables(s, &self.table2_pooled, |r| r.up_to.iter().map(Cell::text).collect());
            }
            if !self.paired_chains.is_empty() {
                let _ = writeln!(
                    s,
                    "\n### Paired comparisons of whole chains\n\nOver the chain episodes both policies ran (the same activity and seed: the same table and the same first video), the outcome being the whole chain done, by the activity's level: the difference in points, the pairs only the first / only the second completed, McNemar's exact two-sided p, runs paired by training seed (the others by rank in seed order); `*`: below 0.05 after Holm's correction over this table's {} tests (the comparisons chosen with `--compare`, where given), a family of its own.\n",
                    self.paired_chains_tests
                );
                paired_table(s, &self.paired_chains);
            }
            if self.table2.iter().any(|r| !r.broke.is_empty()) {
                let _ = writeln!(
                    s,
                    "\n### Chains: where they broke\n\nThe chain episodes whose first failure was each step, and of those the ones whose step video was implausible (a step's video is generated from the last frame of the step before)."
                );
                chain_tables(s, &self.table2, |r| {
                    r.broke.iter().map(|(n, bad)| format!("{n} ({bad} with an implausible video)")).collect()
                });
            }
            // By recipe where some recipe has several runs, by policy otherwise.
            let reach_rows = if self.table2_pooled.is_empty() { &self.table2 } else { &self.table2_pooled };
            if reach_rows.iter().flat_map(|r| &r.reached).any(|c| c.median_cm.is_some()) {
                let _ = writeln!(
                    s,
                    "\n### Chains: reaching each step's start point\n\nOf the episodes that attempted a step (every step before it succeeded), those whose grip centre came within {REACH_CM} cm of where the step's motion starts, and the median closest approach{}.",
                    if self.table2_pooled.is_empty() { "" } else { "; the recipes of the pooled table" }
                );
                chain_tables(s, reach_rows, |r| r.reached.iter().map(ReachCell::text).collect());
            }
        }
    }

    /// The failure analysis of every policy (the paper's split: a bad generated video, a failed
    /// grasp, a failure after the grasp), its figure, and the instructions' new words.
    fn md_failures(&self, s: &mut String) {
        let _ = writeln!(s, "\n## Failure analysis\n");
        if self.failures.is_empty() {
            let _ = writeln!(s, "No policy was evaluated.");
        } else {
            let _ = writeln!(
                s,
                "Each policy's failures by what went wrong: the episode's generated video was implausible (the generator's label), or it was plausible and the robot never got hold of the task's object or fixture (lifted or pushed it 1.5 cm, moved the drawer or door, pressed the button 2 mm: a failed grasp), or got hold of it and still failed. RT1 never sees the video, so none of its failures is put down to one. The last column is the share of the level's videos that were implausible, the generator's rate by level as it fell (0% for RT1: not its input).\n\n![Failures by cause]({})\n",
                self.failure_figure_file()
            );
            let _ = writeln!(
                s,
                "| policy | level | episodes | failures | after an implausible video | failed grasp | failed after the grasp | videos implausible |"
            );
            let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
            for f in &self.failures {
                let _ = writeln!(
                    s,
                    "| {} (`{}`) | {} | {} | {} | {} | {} | {} | {:.0}% |",
                    label(&f.variant),
                    f.policy,
                    f.level,
                    f.episodes,
                    f.failures,
                    f.failures_implausible,
                    f.failed_grasp,
                    f.failed_after_grasp,
                    100.0 * f.implausible_share()
                );
            }
        }
        if !self.words.is_empty() {
            let _ = writeln!(
                s,
                "\n### Instruction words at OTG and MTG\n\nWhere every word of an unseen task's instruction occurs in the training instructions, a language-conditioned policy (RT1) can get credit from the words alone; the new words are the ones its training never had.\n"
            );
            let _ = writeln!(s, "| level | task | episodes with every word seen in training | new words |");
            let _ = writeln!(s, "|---|---|---|---|");
            for w in &self.words {
                let new = if w.new_words.is_empty() { "-".to_string() } else { w.new_words.join(", ") };
                let _ = writeln!(s, "| {} | {} | {}/{} | {} |", w.level, w.task, w.all_seen, w.episodes, new);
            }
        }
    }

    /// Success with and without the target's twin on the table, per policy and level.
    fn md_twins(&self, s: &mut String) {
        if self.twins.is_empty() {
            return;
        }
        let _ = writeln!(
            s,
            "\n### With and without the target's twin\n\nIn the scenes that hold the target's twin (a second instance of its type in another colour), only the instruction's colour (RT1) or where the generated video's hand goes (the video-conditioned policies; RT1-GC's goal image) says which of the two to act on; in the others the object's type alone says it. Success in each (not paired: different scenes).\n"
        );
        let _ = writeln!(s, "| policy | level | with the twin | without |");
        let _ = writeln!(s, "|---|---|---|---|");
        for t in &self.twins {
            let _ = writeln!(
                s,
                "| {} (`{}`) | {} | {} | {} |",
                label(&t.variant),
                t.policy,
                t.level,
                t.with_twin.text(),
                t.without.text()
            );
        }
    }

    /// Where the failure figure goes, beside the report: in the pipeline's previews folder.
    pub fn failure_figure_file(&self) -> String {
        format!("previews/{}/failures.svg", self.pipeline)
    }

    /// The failure analysis as a figure (SVG): a bar per policy and level, its episodes split
    /// into successes, failures after an implausible video, failed grasps, failures after the
    /// grasp, and failures of tasks that move nothing.
    pub fn failure_figure(&self) -> String {
        const PARTS: [(&str, &str); 5] = [
            ("success", "#4c9a2a"),
            ("implausible video", "#9e9e9e"),
            ("failed grasp", "#d64541"),
            ("failed after the grasp", "#f39c12"),
            ("failed, nothing to grasp", "#5d6d7e"),
        ];
        let (bar_w, left, top, row_h) = (420.0, 230.0, 40.0, 18.0);
        let height = top + row_h * self.failures.len() as f64 + 30.0;
        let mut svg = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{}\" height=\"{height}\" font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n",
            left + bar_w + 20.0
        );
        let mut x = left;
        for (name, colour) in PARTS {
            svg += &format!(
                "<rect x=\"{x}\" y=\"8\" width=\"10\" height=\"10\" fill=\"{colour}\"/><text x=\"{}\" y=\"17\">{name}</text>\n",
                x + 13.0
            );
            x += 13.0 + 6.5 * name.len() as f64 + 10.0;
        }
        for (k, f) in self.failures.iter().enumerate() {
            let y = top + row_h * k as f64;
            let successes = f.episodes - f.failures;
            let other = f.failures_plausible - f.failed_grasp - f.failed_after_grasp;
            let counts = [successes, f.failures_implausible, f.failed_grasp, f.failed_after_grasp, other];
            svg += &format!(
                "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{} {} (n={})</text>\n",
                left - 6.0,
                y + 12.0,
                xml_escape(&f.policy),
                f.level,
                f.episodes
            );
            let mut at = left;
            for (n, (_, colour)) in counts.iter().zip(PARTS) {
                let w = bar_w * *n as f64 / f.episodes.max(1) as f64;
                if w > 0.0 {
                    svg += &format!(
                        "<rect x=\"{at:.1}\" y=\"{y}\" width=\"{w:.1}\" height=\"{}\" fill=\"{colour}\"/>\n",
                        row_h - 4.0
                    );
                }
                at += w;
            }
        }
        svg += &format!("<text x=\"{left}\" y=\"{}\">share of the level's episodes</text>\n</svg>\n", height - 8.0);
        svg
    }

    /// What the evaluation cost, the episode previews, and every policy's provenance.
    fn md_cost_previews_provenance(&self, s: &mut String) {
        let t = &self.timing;
        let _ = writeln!(s, "\n## Cost of the evaluation\n");
        let _ = writeln!(
            s,
            "{:.0} episodes per hour per core ({:.0} s of rollouts): physics and control {:.0}%, rendering {:.0}%, policy inference {:.0}%, other {:.0}%{}.",
            t.episodes_per_hour_per_core,
            t.wall_s,
            100.0 * t.physics,
            100.0 * t.render,
            100.0 * t.inference,
            100.0 * t.other,
            t.outside_rollouts.map(|o| format!("; outside the rollouts (video generation, policy loading, scheduling) {:.0}% of the eval tasks' time", 100.0 * o)).unwrap_or_default()
        );
        if !self.previews.is_empty() {
            let _ = writeln!(s, "\n## Episode previews\n");
            let _ = writeln!(s, "The generated human video (left) beside the robot's rollout (right), animated PNG.\n");
            for p in &self.previews {
                let _ = writeln!(
                    s,
                    "- [`{}` on {} ({}, seed {}): {}]({})",
                    p.policy,
                    p.what,
                    p.level,
                    p.seed,
                    if p.success { "success" } else { "failure" },
                    p.file
                );
            }
        }
        let _ = writeln!(s, "\n## Provenance\n");
        let _ = writeln!(s, "Human videos: {}.\n", self.generators.join(", "));
        let _ = writeln!(
            s,
            "| policy | variant | checkpoint | config | settings | steps | seed | action targets | dataset | mixture |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for p in &self.policies {
            let mix: Vec<String> = p.mixture.iter().map(|m| format!("{}={}", m.source, m.weight)).collect();
            let _ = writeln!(
                s,
                "| `{}` | {} | `{}` | {} | {} | {} | {} | {} | `{}` | {} |",
                p.policy,
                p.variant,
                &p.checkpoint[..12.min(p.checkpoint.len())],
                p.config,
                if p.settings.is_empty() { "-".to_string() } else { format!("`{}`", p.settings.join("`, `")) },
                p.steps,
                p.seed.map_or("-".to_string(), |s| s.to_string()),
                if p.label_sigma > 0.0 { format!("Gaussian, sigma {} bins", p.label_sigma) } else { "one-hot".into() },
                &p.dataset[..12.min(p.dataset.len())],
                if mix.is_empty() { "all demos alike".to_string() } else { mix.join(", ") }
            );
        }
    }
}

/// A table of one row a (level, task) and a column a policy (its `names`), under `heading`.
fn by_task_table<'a, C: Iterator<Item = String>>(
    s: &mut String,
    heading: &str,
    names: impl Iterator<Item = &'a str>,
    rows: impl Iterator<Item = (&'a String, &'a String, C)>,
) {
    let names: Vec<String> = names.map(|n| format!("`{n}`")).collect();
    let _ = writeln!(s, "{heading}");
    let _ = writeln!(s, "| level | task | {} |", names.join(" | "));
    let _ = writeln!(s, "|---|---|{}", "---|".repeat(names.len()));
    for (level, task, cells) in rows {
        let _ = writeln!(s, "| {level} | {task} | {} |", cells.collect::<Vec<_>>().join(" | "));
    }
}

/// The rows of a paired-comparison table, under its header.
fn paired_table(s: &mut String, rows: &[PairedRow]) {
    let _ = writeln!(s, "| first | second | runs | MG | G | OTG | MTG | G+OTG+MTG | all |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let cells: Vec<String> = r.levels.iter().map(PairedCell::text).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} |",
            pair_names(r),
            r.runs,
            cells.join(" | "),
            r.unseen.text(),
            r.all.text()
        );
    }
    run_table(s, rows);
}

/// A comparison's first two cells: each recipe's label and name.
fn pair_names(r: &PairedRow) -> String {
    format!("{} (`{}`) | {} (`{}`)", r.first.label(), r.first.name, r.second.label(), r.second.name)
}

/// The comparisons of recipes with several runs, run by run: at each level with episodes
/// (and over all levels where there are several), each run pairing's discordant pairs and
/// the sign test over the pairings.
fn run_table(s: &mut String, rows: &[PairedRow]) {
    let rows: Vec<&PairedRow> = rows.iter().filter(|r| r.by_run.len() > 1).collect();
    if rows.is_empty() {
        return;
    }
    let _ = writeln!(
        s,
        "\nRun by run: the pairs only the first / only the second succeeded on, for each pairing of a training run with a run (runs of the same training seed together, the others by rank in seed order; against a recipe of one run, each run of the other is set against it), and the pairings won, lost and even with the sign test's two-sided p. Runs of one recipe differ more than the episodes of one run do: the pooled test above speaks for these checkpoints, the sign test for the recipe (with n pairings its p cannot fall below 2^(1-n)).\n"
    );
    let _ = writeln!(s, "| first | second | level | each run pairing | won:lost (even) | sign test p |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for r in rows {
        // The levels any pairing ran: against a recipe of one run, the comparison's own cells
        // count only the first pairing.
        let levels: Vec<usize> =
            (0..LEVELS.len()).filter(|&l| r.by_run.iter().any(|p| p.levels[l].pairs > 0)).collect();
        let mut scopes: Vec<(&str, Option<usize>)> = levels.iter().map(|&l| (LEVELS[l], Some(l))).collect();
        if levels.len() > 1 {
            scopes.push(("all", None));
        }
        for (name, level) in scopes {
            let counts: Vec<String> = r
                .by_run
                .iter()
                .map(|p| level.map_or(&p.all, |l| &p.levels[l]))
                .filter(|c| c.pairs > 0)
                .map(|c| format!("{}:{}", c.first_only, c.second_only))
                .collect();
            let signs = r.run_signs(level);
            let _ = writeln!(
                s,
                "| {} | {name} | {} | {}:{} ({}) | {:.3} |",
                pair_names(r),
                counts.join(", "),
                signs.ahead,
                signs.behind,
                signs.even,
                signs.p()
            );
        }
    }
}

/// Table 2's layout, one table per activity (a row per policy, a column per step), with
/// `cells` for each row's steps.
fn chain_tables(s: &mut String, rows: &[ChainRow], cells: impl Fn(&ChainRow) -> Vec<String>) {
    let mut last = None;
    for r in rows {
        if last != Some((&r.activity, r.steps.len())) {
            let steps: Vec<String> = r.steps.iter().enumerate().map(|(i, t)| format!("{}: {t}", i + 1)).collect();
            let _ = writeln!(s, "\n`{}` ({})\n", r.activity, r.level);
            let _ = writeln!(s, "| policy | {} |", steps.join(" | "));
            let _ = writeln!(s, "|---|{}", "---|".repeat(r.steps.len()));
            last = Some((&r.activity, r.steps.len()));
        }
        let names = if r.runs.is_empty() { std::slice::from_ref(&r.policy) } else { r.runs.as_slice() };
        let names: Vec<String> = names.iter().map(|n| format!("`{n}`")).collect();
        let _ = writeln!(s, "| {} ({}) | {} |", label(&r.variant), names.join(", "), cells(r).join(" | "));
    }
}

/// `text` with XML's special characters escaped.
fn xml_escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}
