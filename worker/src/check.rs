//! Checks of a pipeline's stage parameters that can be made before it runs: the kinds this
//! crate executes know their parameters, so `g2a submit` and `g2a run` refuse a pipeline
//! whose evaluation names a level or task the suite does not have, whose training names an
//! unknown variant or configuration, whose chains name activities the planner cannot plan,
//! or whose stages lack the inputs they need, instead of
//! failing its tasks later. Each error names the stage and the parameter.

use protocol::PipelineSpec;
use sim_workers::{Split, Suite};

/// The external generator a `generator` parameter names: `None` for the built-in `"sim"`.
pub fn generator_name(value: &str) -> Result<Option<&str>, String> {
    match value {
        "sim" => Ok(None),
        other => match other.strip_prefix("zenoh:") {
            Some(name) if !name.is_empty() => Ok(Some(name)),
            _ => Err(format!("`generator` is `{other}`; use \"sim\" or \"zenoh:NAME\" (an external generator)")),
        },
    }
}

/// The external generator a task's `generator` parameter names (`None` for the built-in one).
pub fn task_generator<'c>(ctx: &'c crate::TaskContext<'_>) -> Result<Option<&'c str>, String> {
    generator_name(ctx.param_str("generator", "sim")?).map_err(|e| format!("parameter {e}"))
}

/// The policy server a `placement` parameter names: `None` for `"in-process"`.
pub fn placement_server(value: &str) -> Result<Option<&str>, String> {
    match value {
        "in-process" => Ok(None),
        other => match other.strip_prefix("server:") {
            Some(name) if !name.is_empty() => Ok(Some(name)),
            _ => Err(format!(
                "`placement` is `{other}`; use \"in-process\" or \"server:NAME\" (a worker with the `policy` capability)"
            )),
        },
    }
}

/// Whether the eval parameter `terminate` keeps the policy's terminate predictions
/// (`"policy"`, the default) or drops them (`"ignore"`).
pub fn keeps_terminate(value: &str) -> Result<bool, String> {
    match value {
        "policy" => Ok(true),
        "ignore" => Ok(false),
        other => Err(format!("parameter `terminate` is `{other}`; use \"policy\" (the default) or \"ignore\"")),
    }
}

/// The `generator` parameter, the videos' `frames`, `fps` and `implausible`, and `placement`
/// where the stage's policies run.
fn check_sources(p: crate::Params) -> Result<(), String> {
    let stage = p.0;
    let with_stage = |e: String| format!("stage `{}`: {e}", stage.name);
    generator_name(p.str("generator", "sim")?).map_err(with_stage)?;
    crate::eval::video_shape(p).map_err(with_stage)?;
    if stage.kind != "generate" {
        placement_server(p.str("placement", "in-process")?).map_err(with_stage)?;
    }
    Ok(())
}

/// Every problem found, one line each (empty: nothing found).
pub fn check_pipeline(spec: &PipelineSpec, suite: &Suite) -> Vec<String> {
    let mut problems = Vec::new();
    let kind_of = |name: &str| spec.stages.iter().find(|s| s.name == name).map(|s| s.kind.as_str());
    for stage in &spec.stages {
        let name = &stage.name;
        if let Some(e) = crate::unknown_param(stage) {
            problems.push(e);
            continue;
        }
        let p = crate::Params(stage);
        let has_input = |kind: &str| stage.inputs.iter().any(|i| kind_of(i) == Some(kind));
        if matches!(stage.kind.as_str(), "collect" | "eval" | "chain")
            && let Err(e) = crate::eval::view(p)
        {
            problems.push(e);
            continue;
        }
        let result: Result<(), String> = match stage.kind.as_str() {
            "collect" => (|| {
                let split = p.str("split", "train")?;
                let split = Split::parse(split).map_err(|e| format!("stage `{name}`: `split`: {e}"))?;
                for t in p.strings("tasks")? {
                    suite.check_membership(&t, split).map_err(|e| format!("stage `{name}`: `tasks`: {e}"))?;
                }
                Ok(())
            })(),
            "chain" => (|| {
                if !has_input("train") {
                    return Err(format!("stage `{name}` (chain) has no `train` stage among its inputs"));
                }
                check_sources(p)?;
                let requests = crate::chain::activity_requests(p, suite).map_err(|e| format!("stage `{name}`: {e}"))?;
                let planner = crate::planner::Planner::from_param(p.value("planner")?)
                    .map_err(|e| format!("stage `{name}`: {e}"))?;
                // The built-in plans can be checked now; a chat planner's only when it answers.
                if planner == crate::planner::Planner::Builtin {
                    planner.plan_all(suite, &requests).map_err(|e| format!("stage `{name}`: {e}"))?;
                }
                Ok(())
            })(),
            "generate" | "eval" => (|| {
                check_sources(p)?;
                if stage.kind == "generate" {
                    crate::sim::generate_settings(p).map_err(|e| format!("stage `{name}`: {e}"))?;
                }
                if stage.kind == "eval" {
                    if !has_input("train") {
                        return Err(format!("stage `{name}` (eval) has no `train` stage among its inputs"));
                    }
                    let mut levels = p.strings("levels")?;
                    if levels.is_empty() {
                        levels = sim_workers::Level::ALL.iter().map(|l| l.as_str().to_string()).collect();
                    }
                    let mut splits = Vec::new();
                    for l in &levels {
                        match Split::parse(l) {
                            Ok(s @ Split::Eval(_)) => splits.push(s),
                            _ => {
                                return Err(format!(
                                    "stage `{name}`: `levels` lists `{l}`; levels are MG, G, OTG and MTG"
                                ));
                            }
                        }
                    }
                    for l in p.strings("preview_levels")? {
                        if !levels.contains(&l) {
                            return Err(format!(
                                "stage `{name}`: `preview_levels` lists `{l}`, which is not among its levels {levels:?}"
                            ));
                        }
                    }
                    crate::eval::PreviewOutcome::named(p.str("preview_outcome", "any")?)
                        .map_err(|e| format!("stage `{name}`: {e}"))?;
                    crate::eval::decoding(p)?;
                    if let Some(v) = p.value("terminate")? {
                        keeps_terminate(v.as_str().unwrap_or("(not a string)"))
                            .map_err(|e| format!("stage `{name}`: {e}"))?;
                    }
                    for t in p.strings("tasks")? {
                        if suite.task(&t).is_none() {
                            return Err(format!("stage `{name}`: `tasks` lists `{t}`, which the suite does not have"));
                        }
                        if !splits.iter().any(|s| suite.check_membership(&t, *s).is_ok()) {
                            return Err(format!("stage `{name}`: task `{t}` is in none of the levels {levels:?}"));
                        }
                    }
                }
                Ok(())
            })(),
            "train" => (|| {
                if !has_input("dataset") {
                    return Err(format!("stage `{name}` (train) has no `dataset` stage among its inputs"));
                }
                let variant = p.str("variant", "gen2act")?;
                trainer::Variant::named(variant).map_err(|e| format!("stage `{name}`: {e}"))?;
                crate::train::stage_config(p)?;
                crate::train::stage_mixture(p)?;
                Ok(())
            })(),
            "dataset" if !has_input("generate") => {
                Err(format!("stage `{name}` (dataset) has no `generate` stage among its inputs"))
            }
            _ => Ok(()),
        };
        if let Err(e) = result {
            problems.push(e);
        }
    }
    problems
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> PipelineSpec {
        PipelineSpec::parse(text, "test.toml").expect("spec")
    }

    #[test]
    fn the_shipped_pipelines_pass_and_bad_parameters_are_named() {
        let suite = Suite::builtin().expect("suite");
        // Every pipeline the project ships, so that a new example is checked without being listed.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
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
name = "eval"
kind = "eval"
inputs = ["policy"]
[stages.params]
levels = ["XG"]
[[stages]]
name = "chains"
kind = "chain"
inputs = ["policy"]
[stages.params]
activities = ["tidy_block", "juggle"]
[[stages]]
name = "chat"
kind = "chain"
inputs = ["policy"]
[stages.params]
planner = { url = "127.0.0.1:8000", model = "m" }
[[stages]]
name = "served"
kind = "eval"
inputs = ["policy"]
[stages.params]
placement = "gpu1"
[[stages]]
name = "diagnostic"
kind = "eval"
inputs = ["policy"]
[stages.params]
terminate = "never"
[[stages]]
name = "shown"
kind = "eval"
inputs = ["policy"]
[stages.params]
levels = ["G"]
preview_levels = ["MTG"]
[[stages]]
name = "successful"
kind = "eval"
inputs = ["policy"]
[stages.params]
preview_outcome = "successes"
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
name = "dim"
kind = "train"
inputs = ["data"]
[stages.params]
brightness = "high"
[[stages]]
name = "misspelt"
kind = "train"
inputs = ["data"]
[stages.params]
constrast = 0.4
[[stages]]
name = "few"
kind = "eval"
inputs = ["policy"]
[stages.params]
episode = 48
[[stages]]
name = "many"
kind = "collect"
[stages.params]
demos = 32
[[stages]]
name = "videos"
kind = "generate"
inputs = ["robot"]
[stages.params]
placement = "in-process"
[[stages]]
name = "listed"
kind = "eval"
inputs = ["policy"]
[stages.params]
tasks = "push_block"
[[stages]]
name = "handed"
kind = "generate"
inputs = ["robot"]
[stages.params]
generator = "zenoh:veo"
hand_share = 0.5
[[stages]]
name = "overhanded"
kind = "generate"
inputs = ["robot"]
[stages.params]
hand_share = 1.5
[[stages]]
name = "unlikely"
kind = "eval"
inputs = ["policy"]
[stages.params]
implausible = 2.0
[[stages]]
name = "lit"
kind = "collect"
[stages.params]
shadows = "yes"
[[stages]]
name = "huge"
kind = "eval"
inputs = ["policy"]
[stages.params]
size = 4096
[[stages]]
name = "averaged"
kind = "eval"
inputs = ["policy"]
[stages.params]
decode = "mean"
placement = "server:gpu-1"
[[stages]]
name = "median"
kind = "eval"
inputs = ["policy"]
[stages.params]
decode = "median"
"#,
        );
        let problems = check_pipeline(&bad, &suite).join("\n");
        assert!(problems.contains("stage `robot`: `tasks`: "), "{problems}");
        assert!(problems.contains("stage `policy` (train) has no `dataset` stage"), "{problems}");
        assert!(problems.contains("stage `eval`: `levels` lists `XG`"), "{problems}");
        assert!(problems.contains("stage `chains`: activity `juggle` is not in suite"), "{problems}");
        assert!(problems.contains("stage `chat`: `planner.url`"), "{problems}");
        assert!(problems.contains("stage `served`: `placement` is `gpu1`"), "{problems}");
        assert!(problems.contains("stage `diagnostic`: parameter `terminate` is `never`"), "{problems}");
        assert!(problems.contains("stage `shown`: `preview_levels` lists `MTG`"), "{problems}");
        assert!(problems.contains("stage `successful`: parameter `preview_outcome` is `successes`"), "{problems}");
        assert!(problems.contains("stage `jittered`: train.contrast (1.5) must be in [0, 1)"), "{problems}");
        assert!(problems.contains("stage `dim`: parameter `brightness` must be a number"), "{problems}");
        assert!(problems.contains("stage `lit`: parameter `shadows` must be true or false"), "{problems}");
        assert!(problems.contains("stage `huge`: parameter `size` must be 1 to 2048"), "{problems}");
        assert!(problems.contains("stage `averaged`: `decode = \"mean\"`: a policy server answers"), "{problems}");
        assert!(problems.contains("stage `median`: parameter `decode`: `median` is not a decoding"), "{problems}");
        assert!(
            problems.contains("stage `misspelt` (train): unknown parameter `constrast` (did you mean `contrast`?)"),
            "{problems}"
        );
        // Every kind refuses a name it does not read, with the nearest one it does.
        assert!(problems.contains("stage `few` (eval): unknown parameter `episode` (did you mean `episodes`?)"));
        assert!(problems.contains("stage `many` (collect): unknown parameter `demos`; collect stages take split,"));
        // A parameter of another kind is not read by this one.
        assert!(problems.contains("stage `videos` (generate): unknown parameter `placement`"), "{problems}");
        // A list given as a string is an error, not every task.
        assert!(problems.contains("stage `listed`: parameter `tasks` must be a list of strings"), "{problems}");
        // Queries on the hand need the simulator's segmentation.
        assert!(
            problems.contains("stage `handed`: parameter `hand_share` is 0.5, but queries on the hand"),
            "{problems}"
        );
        assert!(problems.contains("stage `overhanded`: parameter `hand_share` is 1.5; it is a share"), "{problems}");
        // The videos' settings of an eval stage are read at submit as its executor reads them.
        assert!(problems.contains("stage `unlikely`: parameter `implausible` is 2; it is a share"), "{problems}");
    }
}
