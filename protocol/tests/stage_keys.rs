//! Every shipped pipeline's stages, as `g2a run` sends them with and without `--quick`, against
//! the list recorded in `tests/data/stage_keys.tsv`: a change to how specs are parsed (typed
//! parameters, matrices) must leave each stage's scheduling fields and the digest its task keys
//! hash (`StageSpec::effect_json`) as they were, or the stores' caches would not be found.
//! After a change that is meant to move them, write the list anew with
//! `G2A_BLESS=1 cargo test -p protocol --test stage_keys` and say in the commit why.

use std::path::PathBuf;

use protocol::PipelineSpec;

/// This crate's folder, as the test runner says at run time: a binary built in a clone that
/// shares this target folder keeps that clone's path in `env!`.
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}

fn examples() -> Vec<PathBuf> {
    let dir = manifest_dir().join("../examples");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("examples")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
}

/// One line a stage: file, quick or plain, name, kind, inputs, shards, requires, retries,
/// heartbeat, from_cache, and the first 16 hex digits of its effect's BLAKE3.
fn lines() -> String {
    let mut out = String::new();
    for file in examples() {
        let name = file.file_name().expect("name").to_string_lossy().to_string();
        for quick in [false, true] {
            let mut spec = PipelineSpec::load(&file).unwrap_or_else(|e| panic!("{e}"));
            spec.resolve_quick(quick).expect("quick");
            let mut stages: Vec<_> = spec.stages.iter().collect();
            stages.sort_by(|a, b| a.name.cmp(&b.name));
            for s in stages {
                let requires: Vec<String> = s.requires.iter().map(|c| format!("{c:?}")).collect();
                let digest = blake3::hash(s.effect_json().as_bytes()).to_hex();
                out.push_str(&format!(
                    "{name}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\n",
                    if quick { "quick" } else { "plain" },
                    s.name,
                    s.kind,
                    s.inputs.join(","),
                    s.shards,
                    requires.join(","),
                    s.retries,
                    s.heartbeat_timeout_ms,
                    s.from_cache,
                    &digest.as_str()[..16],
                ));
            }
        }
    }
    out
}

#[test]
fn the_shipped_pipelines_give_the_stages_and_task_keys_they_gave() {
    let path = manifest_dir().join("tests/data/stage_keys.tsv");
    let now = lines();
    if std::env::var_os("G2A_BLESS").is_some() {
        std::fs::write(&path, &now).expect("write the list");
        return;
    }
    let recorded = std::fs::read_to_string(&path).expect("tests/data/stage_keys.tsv");
    let mut differ = Vec::new();
    for (a, b) in recorded.lines().zip(now.lines()) {
        if a != b {
            differ.push(format!("recorded {a}\n     now {b}"));
        }
    }
    assert!(
        differ.is_empty(),
        "{} lines differ, the first:\n{}",
        differ.len(),
        differ.iter().take(5).cloned().collect::<Vec<_>>().join("\n")
    );
    assert_eq!(recorded.lines().count(), now.lines().count(), "the number of stages changed");
}

#[test]
fn the_touch_table_matrix_says_its_seventy_stages_in_under_a_hundred_lines() {
    let file = manifest_dir().join("../examples/touch_table.toml");
    let text = std::fs::read_to_string(&file).expect("touch_table.toml");
    assert!(text.lines().count() < 100, "{} lines", text.lines().count());
    assert_eq!(PipelineSpec::parse(&text, "touch_table.toml").expect("spec").stages.len(), 70);
}
