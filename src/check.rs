//! Checks of a pipeline's stages against the suite and the trainer, made before it runs:
//! `g2a submit` and `g2a run` refuse a pipeline whose evaluation names a task the suite does
//! not have, whose training names an unknown variant or a configuration out of range, whose
//! chains name activities the planner cannot plan, or whose stages lack the inputs they
//! need, instead of failing its tasks later. The parameters' names, types and ranges were
//! checked when the spec was parsed ([`protocol::Stage`]). Each error names the stage.

use protocol::stage::{ChainParams, CollectParams, EvalParams, Stage, TrainParams};
use protocol::{PipelineSpec, StageSpec};
use sim_workers::{Split, Suite};

use eval::planner::{Plan, Planner};

/// Every problem found, one line each (empty: nothing found).
pub fn check_pipeline(spec: &PipelineSpec, suite: &Suite) -> Vec<String> {
    let kind_of = |name: &str| spec.stages.iter().find(|s| s.name == name).map(|s| s.kind.as_str());
    let mut problems = Vec::new();
    for stage in &spec.stages {
        let has_input = |kind: &str| stage.inputs.iter().any(|i| kind_of(i) == Some(kind));
        let needs = |kind: &str| {
            if has_input(kind) {
                Ok(())
            } else {
                Err(format!("stage `{}` ({}) has no `{kind}` stage among its inputs", stage.name, stage.kind))
            }
        };
        let result = stage.parsed().and_then(|parsed| match &parsed {
            Stage::Collect(p) => check_collect(stage, p, suite),
            Stage::Generate(p) => {
                datagen::generate_settings(p).map(|_| ()).map_err(|e| format!("stage `{}`: {e}", stage.name))
            }
            Stage::Dataset(_) => needs("generate"),
            Stage::Train(p) => needs("dataset").and_then(|()| check_train(stage, p)),
            Stage::Eval(p) => needs("train").and_then(|()| check_eval(stage, p, suite)),
            Stage::Chain(p) => needs("train").and_then(|()| check_chain(stage, p, suite)),
            _ => Ok(()),
        });
        if let Err(e) = result {
            problems.push(e);
        }
    }
    problems
}

fn check_collect(stage: &StageSpec, p: &CollectParams, suite: &Suite) -> Result<(), String> {
    let name = &stage.name;
    let split = Split::parse(&p.split).map_err(|e| format!("stage `{name}`: `split`: {e}"))?;
    for t in &p.tasks {
        suite.check_membership(t, split).map_err(|e| format!("stage `{name}`: `tasks`: {e}"))?;
    }
    Ok(())
}

fn check_train(stage: &StageSpec, p: &TrainParams) -> Result<(), String> {
    trainer::Variant::named(&p.variant).map_err(|e| format!("stage `{}`: {e}", stage.name))?;
    training::stage_config(&stage.name, p).map(|_| ()).map_err(|e| e.to_string())
}

fn check_eval(stage: &StageSpec, p: &EvalParams, suite: &Suite) -> Result<(), String> {
    let name = &stage.name;
    let levels: Vec<&str> = p.levels.iter().map(|l| l.as_str()).collect();
    for t in &p.tasks {
        if suite.task(t).is_none() {
            return Err(format!("stage `{name}`: `tasks` lists `{t}`, which the suite does not have"));
        }
        if !p.levels.iter().any(|l| suite.check_membership(t, Split::Eval(*l)).is_ok()) {
            return Err(format!("stage `{name}`: task `{t}` is in none of the levels {levels:?}"));
        }
    }
    Ok(())
}

fn check_chain(stage: &StageSpec, p: &ChainParams, suite: &Suite) -> Result<(), String> {
    let with_stage = |e: eval::planner::PlanError| format!("stage `{}`: {e}", stage.name);
    let requests = eval::chain::activity_requests(p, suite).map_err(with_stage)?;
    // The built-in plans can be checked now; a chat planner's only when it answers.
    if p.planner == Planner::Builtin {
        p.planner.plan_all(suite, &requests).map_err(with_stage)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> PipelineSpec {
        PipelineSpec::parse(text, "test.toml").expect("spec")
    }

    #[test]
    fn the_shipped_pipelines_pass_and_what_the_suite_and_trainer_refuse_is_named() {
        let suite = Suite::builtin().expect("suite");
        // Every pipeline the project ships, so that a new example is checked without being listed.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
        let mut files: Vec<std::path::PathBuf> = std::fs::read_dir(&dir)
            .expect("examples")
            .map(|e| e.expect("entry").path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        assert!(files.iter().any(|p| p.ends_with("tabletop.toml")), "the examples are in {}", dir.display());
        for file in &files {
            let text = std::fs::read_to_string(file).expect("example");
            let problems = check_pipeline(&spec(&text), &suite);
            assert!(problems.is_empty(), "{}: {problems:?}", file.display());
        }
        let bad = spec(
            r#"
name = "bad"
[[stages]]
name = "robot"
kind = "collect"
[stages.params]
tasks = ["open_door"]
[[stages]]
name = "policy"
kind = "train"
inputs = ["robot"]
[stages.params]
variant = "rt2"
[[stages]]
name = "chains"
kind = "chain"
inputs = ["policy"]
[stages.params]
activities = ["tidy_block", "juggle"]
[[stages]]
name = "data"
kind = "dataset"
inputs = ["robot"]
[[stages]]
name = "jittered"
kind = "train"
inputs = ["data"]
[stages.params]
contrast = 1.5
[[stages]]
name = "unknown"
kind = "eval"
inputs = ["policy"]
[stages.params]
tasks = ["juggle"]
[[stages]]
name = "elsewhere"
kind = "eval"
inputs = ["policy"]
[stages.params]
levels = ["MG"]
tasks = ["open_door"]
[[stages]]
name = "orphan"
kind = "eval"
inputs = ["data"]
[[stages]]
name = "few"
kind = "generate"
inputs = ["robot"]
[stages.params]
queries = 0
"#,
        );
        let problems = check_pipeline(&bad, &suite).join("\n");
        assert!(problems.contains("stage `robot`: `tasks`: "), "{problems}");
        assert!(problems.contains("stage `policy` (train) has no `dataset` stage"), "{problems}");
        assert!(problems.contains("stage `chains`: activity `juggle` is not in suite"), "{problems}");
        assert!(problems.contains("stage `data` (dataset) has no `generate` stage"), "{problems}");
        assert!(problems.contains("stage `jittered`: train.contrast (1.5) must be in [0, 1)"), "{problems}");
        assert!(
            problems.contains("stage `unknown`: `tasks` lists `juggle`, which the suite does not have"),
            "{problems}"
        );
        assert!(
            problems.contains("stage `elsewhere`: task `open_door` is in none of the levels [\"MG\"]"),
            "{problems}"
        );
        assert!(problems.contains("stage `orphan` (eval) has no `train` stage"), "{problems}");
        assert!(problems.contains("stage `few`: parameter `queries`"), "{problems}");
    }
}
