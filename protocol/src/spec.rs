//! Pipeline specifications: a TOML file of stages that form a DAG through their inputs.
//!
//! ```toml
//! name = "tabletop"
//! priority = 2
//!
//! [[stages]]
//! name = "collect"
//! kind = "collect"
//! shards = 8
//! requires = ["sim", "render"]
//! [stages.params]
//! episodes = 4
//! ```
//!
//! A parsed [`PipelineSpec`] is always valid: unique stage names, known inputs, no cycle,
//! at least one shard.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};

use toml::de::DeTable;

use crate::stage::Stage;

/// Worker capabilities a stage may require.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Capability {
    /// Runs the MuJoCo simulator.
    Sim,
    /// Renders images.
    Render,
    /// Trains policies.
    Train,
    /// Serves policy inference.
    Policy,
    /// Has a GPU.
    Gpu,
    /// Runs the test executors (sleep, echo, fail-n, hang, crash, big-output).
    Test,
}

/// The most shards one stage may have.
pub const MAX_SHARDS: u32 = 100_000;
/// The most shards a pipeline's stages may have together.
pub const MAX_PIPELINE_TASKS: u64 = 1_000_000;
/// The most stages a pipeline may have.
pub const MAX_STAGES: usize = 1_000;
/// The most retries a stage may have.
pub const MAX_RETRIES: u32 = 100;
/// The longest a stage's heartbeat timeout may be, milliseconds (a day).
pub const MAX_HEARTBEAT_TIMEOUT_MS: u64 = 86_400_000;
/// The highest priority a pipeline may have.
pub const MAX_PRIORITY: u32 = 10_000;

/// One stage: an executor kind, its parameters, how many shards, what it needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    /// Unique within the pipeline.
    pub name: String,
    /// Executor kind (for example `collect`, `generate`, `train`, `eval`, `sleep`).
    pub kind: String,
    /// Stages whose outputs this stage consumes.
    #[serde(default)]
    pub inputs: Vec<String>,
    /// Number of tasks the stage expands into.
    #[serde(default = "one")]
    pub shards: u32,
    /// Capabilities a worker needs to run it.
    #[serde(default)]
    pub requires: Vec<Capability>,
    /// Attempts after the first before the task fails.
    #[serde(default = "three")]
    pub retries: u32,
    /// A task without a heartbeat for this long loses its lease, milliseconds.
    #[serde(default = "heartbeat_default")]
    pub heartbeat_timeout_ms: u64,
    /// Executor parameters, passed through.
    #[serde(default)]
    pub params: toml::Table,
    /// The stage's work must come from the store's cache: a file that reuses another
    /// file's stages marks them, and a submission in which any of their tasks would run
    /// (another store, say) is refused instead of redoing the work. Not part of task keys.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub from_cache: bool,
}

fn one() -> u32 {
    1
}
fn three() -> u32 {
    3
}
fn heartbeat_default() -> u64 {
    10_000
}
fn priority_default() -> u32 {
    1
}

/// A pipeline: a name, a priority, and stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSpec {
    /// Pipeline name (its identity across resubmissions).
    pub name: String,
    /// Share of the fleet relative to other pipelines (stride scheduling weight).
    #[serde(default = "priority_default")]
    pub priority: u32,
    /// The stages, in any order.
    pub stages: Vec<StageSpec>,
}

/// A spec that cannot be used, with where the problem is.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{origin}{at}: {message}")]
pub struct SpecError {
    /// The file (or what the text came from).
    pub origin: String,
    /// `:line:column` where known, else empty.
    pub at: String,
    /// What is wrong and how to fix it.
    pub message: String,
}

impl PipelineSpec {
    /// Reads and checks a spec file.
    pub fn load(path: &Path) -> Result<Self, SpecError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SpecError {
            origin: origin.clone(),
            at: String::new(),
            message: format!("cannot read it: {e}"),
        })?;
        Self::parse(&text, &origin)
    }

    /// Parses and checks spec text; `origin` names it in errors. Stages with a `matrix` are
    /// expanded first ([`crate::matrix`]).
    pub fn parse(text: &str, origin: &str) -> Result<Self, SpecError> {
        let located = |span: Option<std::ops::Range<usize>>, message: String| SpecError {
            origin: origin.to_string(),
            at: span.map(|s| line_col(text, s.start)).map(|(l, c)| format!(":{l}:{c}")).unwrap_or_default(),
            message,
        };
        let doc = DeTable::parse(text).map_err(|e| located(e.span(), e.message().trim().to_string()))?;
        let doc = crate::matrix::expand(doc).map_err(|e| located(Some(e.span), e.message))?;
        let stages = doc.get_ref().get("stages").cloned();
        let spec = PipelineSpec::deserialize(toml::de::Deserializer::from(doc))
            .map_err(|e| located(e.span(), e.message().trim().to_string()))?;
        spec.check().map_err(|message| located(None, message))?;
        // Every stage's parameters as its kind's, so that an error names the parameter's place.
        let stages = stages.as_ref().and_then(|s| s.get_ref().as_array());
        for (i, stage) in spec.stages.iter().enumerate() {
            let params =
                stages.and_then(|a| a.get(i)).and_then(|s| s.get_ref().as_table()).and_then(|t| t.get("params"));
            Stage::from_spanned(&stage.kind, params)
                .map_err(|e| located(e.span, format!("stage `{}` ({}): {}", stage.name, stage.kind, e.message)))?;
        }
        Ok(spec)
    }

    /// The checks [`PipelineSpec::parse`] makes, for a spec that arrived another way (over the
    /// wire, as JSON): its shape and bounds, then each stage's parameters as its kind's.
    pub fn validate(&self) -> Result<(), String> {
        self.check()?;
        for s in &self.stages {
            s.parsed().map_err(|e| format!("stage `{}` ({}): {e}", s.name, s.kind))?;
        }
        Ok(())
    }

    fn check(&self) -> Result<(), String> {
        if self.name.is_empty() || !self.name.chars().all(crate::ids::is_name_char) {
            return Err(format!("pipeline name `{}` must be non-empty letters, digits, `-` or `_`", self.name));
        }
        if self.priority == 0 || self.priority > MAX_PRIORITY {
            return Err(format!("priority {} is out of range; use 1 to {MAX_PRIORITY}", self.priority));
        }
        if self.stages.is_empty() {
            return Err("the pipeline has no stages; add a [[stages]] table".into());
        }
        if self.stages.len() > MAX_STAGES {
            return Err(format!("the pipeline has {} stages; use at most {MAX_STAGES}", self.stages.len()));
        }
        let tasks: u64 = self.stages.iter().map(|s| u64::from(s.shards)).sum();
        if tasks > MAX_PIPELINE_TASKS {
            return Err(format!(
                "the pipeline's stages have {tasks} shards in all; use at most {MAX_PIPELINE_TASKS} (split it into pipelines)"
            ));
        }
        let mut names = BTreeSet::new();
        for s in &self.stages {
            if s.name.is_empty() || s.name.contains('/') || s.name.contains('@') {
                return Err(format!("stage name `{}` must be non-empty, without `/` or `@`", s.name));
            }
            if !names.insert(s.name.as_str()) {
                return Err(format!("stage `{}` is defined twice", s.name));
            }
            if s.kind.is_empty() {
                return Err(format!("stage `{}` has an empty kind", s.name));
            }
            if s.shards == 0 || s.shards > MAX_SHARDS {
                return Err(format!("stage `{}` has {} shards; use 1 to {MAX_SHARDS}", s.name, s.shards));
            }
            if !(100..=MAX_HEARTBEAT_TIMEOUT_MS).contains(&s.heartbeat_timeout_ms) {
                return Err(format!(
                    "stage `{}` has heartbeat_timeout_ms {}; use 100 to {MAX_HEARTBEAT_TIMEOUT_MS} (a day)",
                    s.name, s.heartbeat_timeout_ms
                ));
            }
            if s.retries > MAX_RETRIES {
                return Err(format!("stage `{}` has {} retries; use at most {MAX_RETRIES}", s.name, s.retries));
            }
        }
        for s in &self.stages {
            if let Some(i) = s.inputs.iter().find(|i| !names.contains(i.as_str())) {
                return Err(format!("stage `{}` takes input `{i}`, which is not a stage of this pipeline", s.name));
            }
        }
        self.topological_order().map(|_| ())
    }

    /// Stage names so that every stage comes after its inputs; an error names a cycle.
    pub fn topological_order(&self) -> Result<Vec<String>, String> {
        let deps: BTreeMap<&str, Vec<&str>> =
            self.stages.iter().map(|s| (s.name.as_str(), s.inputs.iter().map(String::as_str).collect())).collect();
        let mut order = Vec::new();
        let mut state: BTreeMap<&str, u8> = BTreeMap::new();
        fn visit<'a>(
            n: &'a str,
            deps: &BTreeMap<&'a str, Vec<&'a str>>,
            state: &mut BTreeMap<&'a str, u8>,
            order: &mut Vec<String>,
        ) -> Result<(), String> {
            match state.get(n) {
                Some(2) => return Ok(()),
                Some(1) => return Err(format!("stage `{n}` depends on itself through its inputs; remove the cycle")),
                _ => {}
            }
            state.insert(n, 1);
            for d in deps.get(n).into_iter().flatten() {
                visit(d, deps, state, order)?;
            }
            state.insert(n, 2);
            order.push(n.to_string());
            Ok(())
        }
        for s in &self.stages {
            visit(&s.name, &deps, &mut state, &mut order)?;
        }
        Ok(order)
    }

    /// Keeps the stages named in `names` and every stage they take inputs from, directly or
    /// through others, and drops the rest; no names keeps every stage. An error names a stage
    /// the pipeline does not have, and the spec is then unchanged.
    pub fn keep_stages(&mut self, names: &[String]) -> Result<(), String> {
        if names.is_empty() {
            return Ok(());
        }
        if let Some(n) = names.iter().find(|n| self.stage(n).is_none()) {
            let have: Vec<&str> = self.stages.iter().map(|s| s.name.as_str()).collect();
            return Err(format!("pipeline `{}` has no stage `{n}`; its stages are {}", self.name, have.join(", ")));
        }
        let mut keep = BTreeSet::new();
        let mut todo: Vec<&str> = names.iter().map(String::as_str).collect();
        while let Some(n) = todo.pop() {
            if keep.insert(n.to_string())
                && let Some(stage) = self.stage(n)
            {
                todo.extend(stage.inputs.iter().map(String::as_str));
            }
        }
        self.stages.retain(|s| keep.contains(&s.name));
        Ok(())
    }

    /// Applies (`quick`) or drops each stage's `params.quick` table: the overrides a quick
    /// run of the pipeline (`g2a run --quick`) takes in place of the stage's own values.
    pub fn resolve_quick(&mut self, quick: bool) -> Result<(), String> {
        for stage in &mut self.stages {
            match stage.params.remove("quick") {
                Some(toml::Value::Table(t)) if quick => stage.params.extend(t),
                Some(toml::Value::Table(_)) | None => {}
                Some(other) => {
                    return Err(format!(
                        "stage `{}`: `params.quick` must be a table, not {}",
                        stage.name,
                        other.type_str()
                    ));
                }
            }
        }
        Ok(())
    }

    /// The stage named `name`.
    pub fn stage(&self, name: &str) -> Option<&StageSpec> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// A canonical JSON text of the spec (for hashing and equality of revisions).
    pub fn canonical_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

impl StageSpec {
    /// The stage's parameters as its kind's ([`Stage`]); an error names the stage.
    pub fn parsed(&self) -> Result<Stage, String> {
        Stage::from_table(&self.kind, &self.params)
            .map_err(|e| format!("stage `{}` ({}): {}", self.name, self.kind, e.message))
    }

    /// A canonical JSON text of what decides this stage's outputs (name-independent
    /// scheduling fields excluded).
    pub fn effect_json(&self) -> String {
        serde_json::json!({"kind": self.kind, "params": self.params, "shards": self.shards}).to_string()
    }
}

/// The executor kinds whose outputs changed for the same stage spec and inputs, with their
/// output versions: part of every task key ([`executor_version`]), so that a bump reruns
/// that kind's tasks and keeps every other kind's cached results. A kind not listed is at
/// version 1. Bump a kind here when its outputs gain or change a field.
pub const KIND_VERSIONS: &[(&str, u32)] = &[
    // 2: episode records carry the grip centre's closest approach to the task's start point.
    // 3: the policy's logits no longer depend on the batch an episode is computed in (the
    // patch embedding's products, `trainer::model::MAX_DOT`), so a rollout's actions may
    // differ from version 2's where two bins were within a few ulps.
    // 4: episode records carry where the grip centre was when the episode ended.
    // 5: the built-in generator's version 2 (the hand planned from positions with the suite's
    // perception error); OTG and MTG drawn in the suite's unseen scenes.
    // 6: episode records carry whether the robot got hold of the task's object and the
    // instruction's words its training never had. 7: those words against the policy's
    // training instructions (6's against its vocabulary, which has every word of the suite).
    // 8: the built-in suite's version 2 (half the scenes with an object task hold the
    // target's twin); records carry `twin`.
    ("eval", 8),
    // 2: chain step records carry the same closest approach, step by step. 3 to 5: as
    // `eval`'s. 6: step records carry `grasped`. 7 and 8: as `eval`'s.
    ("chain", 8),
    // 2: pairs of format 2, whose queries name their frames (and may lie on the human hand,
    // `hand_share`). 3: the built-in generator's version 2; recorded videos (`recorded`).
    // 4: the suite's version 2 (recorded scenes draw target's twins too).
    ("generate", 4),
    // 2: the built-in suite's version 2: half the demos' scenes hold the target's twin.
    ("collect", 2),
];

/// The output version of an executor kind (see [`KIND_VERSIONS`]).
pub fn kind_version(kind: &str) -> u32 {
    KIND_VERSIONS.iter().find(|(k, _)| *k == kind).map_or(1, |(_, v)| *v)
}

/// The executor part of a task key: the code version, the kind and, past version 1, the
/// kind's version (a kind at version 1 keeps the key it had before kinds had versions).
pub fn executor_version(code_version: &str, kind: &str) -> String {
    match kind_version(kind) {
        1 => format!("{code_version}/{kind}"),
        v => format!("{code_version}/{kind}/v{v}"),
    }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map(|i| before.len() - i).unwrap_or(before.len() + 1);
    (line, col)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_kind_version_changes_that_kinds_key_part_alone() {
        assert_eq!(executor_version("0.1.0", "train"), "0.1.0/train", "version 1 keeps the old key");
        assert_eq!(kind_version("no-such-kind"), 1);
        for (kind, v) in KIND_VERSIONS {
            assert!(*v > 1, "list `{kind}` only once it is past version 1");
            assert_eq!(executor_version("0.1.0", kind), format!("0.1.0/{kind}/v{v}"));
        }
    }

    const OK: &str = r#"
name = "demo"
priority = 2

[[stages]]
name = "collect"
kind = "echo"
shards = 3
requires = ["test"]

[[stages]]
name = "train"
kind = "echo"
inputs = ["collect"]
[stages.params]
salt = 10
"#;

    #[test]
    fn a_valid_spec_parses_in_dependency_order() {
        let s = PipelineSpec::parse(OK, "demo.toml").expect("spec");
        assert_eq!(s.topological_order().expect("dag"), vec!["collect", "train"]);
        assert_eq!(s.stage("collect").expect("stage").shards, 3);
        assert_eq!(s.stage("train").expect("stage").retries, 3);
    }

    #[test]
    fn unknown_fields_name_file_line_and_column() {
        let e = PipelineSpec::parse(&OK.replace("shards = 3", "shardz = 3"), "demo.toml").expect_err("typo");
        assert_eq!(e.origin, "demo.toml");
        assert!(e.at.starts_with(":8:"), "{e}");
        assert!(e.message.contains("shardz"), "{e}");
    }

    #[test]
    fn bad_graphs_are_refused() {
        let cyc = OK.replace("kind = \"echo\"\nshards = 3", "kind = \"echo\"\nshards = 3\ninputs = [\"train\"]");
        assert!(PipelineSpec::parse(&cyc, "x").expect_err("cycle").message.contains("itself"));
        let missing = OK.replace("inputs = [\"collect\"]", "inputs = [\"colect\"]");
        assert!(PipelineSpec::parse(&missing, "x").expect_err("missing").message.contains("colect"));
        let dup = OK.replace("name = \"train\"", "name = \"collect\"");
        assert!(PipelineSpec::parse(&dup, "x").expect_err("dup").message.contains("twice"));
        let zero = OK.replace("shards = 3", "shards = 0");
        assert!(PipelineSpec::parse(&zero, "x").expect_err("zero").message.contains("shards"));
    }

    fn selection_spec() -> PipelineSpec {
        PipelineSpec::parse(
            r#"
name = "p"
[[stages]]
name = "robot"
kind = "collect"
[[stages]]
name = "videos"
kind = "generate"
inputs = ["robot"]
[[stages]]
name = "data"
kind = "dataset"
inputs = ["videos"]
[[stages]]
name = "a"
kind = "train"
inputs = ["data"]
[[stages]]
name = "b"
kind = "train"
inputs = ["data"]
[[stages]]
name = "eval-a"
kind = "eval"
inputs = ["a"]
[[stages]]
name = "eval-b"
kind = "eval"
inputs = ["b"]
"#,
            "test",
        )
        .expect("spec")
    }

    fn stage_names(s: &PipelineSpec) -> Vec<&str> {
        s.stages.iter().map(|s| s.name.as_str()).collect()
    }

    #[test]
    fn selected_stages_keep_everything_they_read_from_and_nothing_else() {
        let mut s = selection_spec();
        s.keep_stages(&[]).expect("all");
        assert_eq!(stage_names(&s).len(), 7, "no names keep the whole file");
        let mut s = selection_spec();
        s.keep_stages(&["eval-b".into()]).expect("one eval");
        assert_eq!(stage_names(&s), ["robot", "videos", "data", "b", "eval-b"]);
        let mut s = selection_spec();
        s.keep_stages(&["a".into(), "videos".into()]).expect("two");
        assert_eq!(stage_names(&s), ["robot", "videos", "data", "a"]);
        let mut s = selection_spec();
        let e = s.keep_stages(&["a".into(), "eval-c".into()]).expect_err("unknown");
        assert_eq!(stage_names(&s).len(), 7, "a refused selection changes nothing");
        assert!(
            e.contains("`eval-c`") && e.contains("its stages are robot, videos, data, a, b, eval-a, eval-b"),
            "{e}"
        );
    }
}
