//! Dataset generation as scheduler task kinds: `collect` shards of demonstrations, then
//! `generate` shards of human videos and tracks (the built-in simulator generator, or an
//! external generator over Zenoh), then the `dataset` manifest, on a real cluster.

use std::time::Duration;

mod common;

use common::Cluster;
use sim_workers::Episode;
use sim_workers::datagen::Manifest;
use sim_workers::pair::Pair;

const PAIRS: &str = r#"
name = "pairs"
[[stages]]
name = "robot"
kind = "collect"
shards = 2
requires = ["sim", "render"]
[stages.params]
split = "train"
tasks = ["open_drawer", "push_block"]
episodes = 1
size = 64
[[stages]]
name = "teleop"
kind = "collect"
requires = ["sim", "render"]
[stages.params]
split = "teleop"
tasks = ["pick_can"]
episodes = 1
size = 64
shadows = true
[[stages]]
name = "generate"
kind = "generate"
inputs = ["robot", "teleop"]
shards = 2
requires = ["sim", "render"]
[stages.params]
frames = 8
queries = 16
implausible = 0.5
GENERATOR
[[stages]]
name = "dataset"
kind = "dataset"
inputs = ["generate"]
"#;

fn artifacts(c: &Cluster) -> Vec<serde_json::Value> {
    let o = c.g2a(&["artifacts", "ls", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("json").as_array().cloned().unwrap_or_default()
}

fn get(c: &Cluster, id: &str, name: &str) -> std::path::PathBuf {
    let out = c.store.path().join(name);
    let o = c.g2a(&["artifacts", "get", id, "--out", out.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

fn produced_by(list: &[serde_json::Value], task: &str) -> Vec<String> {
    list.iter()
        .filter(|a| a["producer"].is_object())
        .filter(|a| {
            let p = &a["producer"];
            format!(
                "{}@{}/{}/{}",
                p["pipeline"].as_str().unwrap_or(""),
                p["revision"],
                p["stage"].as_str().unwrap_or(""),
                p["shard"]
            ) == task
        })
        .filter_map(|a| a["id"].as_str().map(str::to_string))
        .collect()
}

#[test]
fn collect_generate_and_dataset_stages_make_a_paired_dataset_on_the_cluster() {
    let mut c = Cluster::new("datagen");
    c.add_worker("sim", "sim,render");
    c.submit(&PAIRS.replace("GENERATOR", ""));
    let counts = c.wait_done("pairs", 6, Duration::from_secs(600));
    assert_eq!(counts.get("completed").copied(), Some(6), "{counts:?}");
    let list = artifacts(&c);
    let manifests = produced_by(&list, "pairs@1/dataset/0");
    assert_eq!(manifests.len(), 1, "{list:?}");
    let m: Manifest = serde_json::from_slice(&std::fs::read(get(&c, &manifests[0], "manifest.json")).expect("read"))
        .expect("manifest");
    assert_eq!(m.pairs.len(), 3, "every episode has its pair");
    let splits: Vec<&str> = m.pairs.iter().map(|p| p.split.as_str()).collect();
    assert_eq!(splits.iter().filter(|s| **s == "train").count(), 2, "{splits:?}");
    assert_eq!(splits.iter().filter(|s| **s == "teleop").count(), 1, "{splits:?}");
    let ids: Vec<&str> = list.iter().filter_map(|a| a["id"].as_str()).collect();
    for p in &m.pairs {
        assert!(ids.contains(&p.episode.as_str()) && ids.contains(&p.pair.as_str()), "{p:?}");
    }
    // A pair links to its robot episode by artifact id, and its tracks match its video.
    let pair = Pair::read(&get(&c, &m.pairs[0].pair, "one.pair.mcap")).expect("pair");
    assert_eq!(pair.episode.file, m.pairs[0].episode);
    assert_eq!(pair.frames.len(), 8);
    assert_eq!(pair.tau_g.queries.len(), 16);
    assert_eq!(pair.info.plausibility, m.pairs[0].plausibility);
    // Each video is rendered as its robot episode was: the same first frame, shadows and all.
    for (k, p) in m.pairs.iter().enumerate() {
        let pair = Pair::read(&get(&c, &p.pair, &format!("{k}.pair.mcap"))).expect("pair");
        let episode = Episode::read(&get(&c, &p.episode, &format!("{k}.mcap"))).expect("episode");
        assert_eq!(episode.info.quality.shadows, p.split == "teleop", "{p:?}");
        assert!(pair.frames[0] == episode.first_frame, "{}: the video's first frame is not its episode's", p.task);
    }
    // Resubmitting with another dataset-stage setting (its shards, part of the task key)
    // reuses every collect and generate task.
    let changed =
        PAIRS.replace("GENERATOR", "").replace("inputs = [\"generate\"]", "inputs = [\"generate\"]\nshards = 2");
    let out = c.submit(&changed);
    assert!(out.contains("(5 tasks from the cache)"), "{out}");
}

#[test]
fn an_external_generator_serves_the_generate_stage_and_its_failures_fail_the_task() {
    let mut c = Cluster::new("extgen");
    c.add_worker("sim", "sim,render");
    // The stand-in model server: a Zenoh client of the coordinator, as a GPU host would be.
    let mut zc = zenoh::Config::default();
    zc.insert_json5("mode", "\"client\"").expect("mode");
    zc.insert_json5("connect/endpoints", &format!("[\"{}\"]", c.endpoint)).expect("connect");
    zc.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
    let session = zenoh::Wait::wait(zenoh::open(zc)).expect("open");
    let (s2, cluster) = (session.clone(), c.cluster.clone());
    std::thread::spawn(move || {
        datagen::generator::serve(&s2, &cluster, "standin", "standin@1", &datagen::generator::drifting_first_frame)
    });
    std::thread::sleep(Duration::from_millis(300));
    let spec = PAIRS
        .replace("GENERATOR", "generator = \"zenoh:standin\"")
        .replace("tasks = [\"open_drawer\", \"push_block\"]", "tasks = [\"push_block\"]")
        .replace(
            "shards = 2\nrequires = [\"sim\", \"render\"]\n[stages.params]\nsplit = \"train\"",
            "requires = [\"sim\", \"render\"]\n[stages.params]\nsplit = \"train\"",
        );
    c.submit(&spec);
    let counts = c.wait_done("pairs", 5, Duration::from_secs(600));
    assert_eq!(counts.get("completed").copied(), Some(5), "{counts:?}");
    let list = artifacts(&c);
    let manifests = produced_by(&list, "pairs@1/dataset/0");
    let m: Manifest =
        serde_json::from_slice(&std::fs::read(get(&c, &manifests[0], "m.json")).expect("read")).expect("manifest");
    assert_eq!(m.pairs.len(), 2);
    assert!(m.generator.contains("standin@1"), "{}", m.generator);
    assert!(m.pairs.iter().all(|p| p.plausibility == sim_workers::Plausibility::Plausible));

    // A generator nobody serves: the generate tasks fail with a clear error, and nothing of
    // theirs is registered.
    let before = artifacts(&c).len();
    let bad = spec
        .replace("generator = \"zenoh:standin\"", "generator = \"zenoh:absent\"\ngenerator_timeout_secs = 2")
        .replace("name = \"generate\"\nkind = \"generate\"", "name = \"generate\"\nkind = \"generate\"\nretries = 0");
    c.submit(&bad);
    let counts = c.wait_done("pairs", 5, Duration::from_secs(120));
    assert_eq!(counts.get("failed").copied(), Some(3), "two generate shards and the dataset: {counts:?}");
    let o = c.g2a(&["watch", "pairs"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("finished with failures: pairs (3 failed tasks)"));
    let o = c.g2a(&["logs", "pairs@2/generate/0"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("zenoh/absent") && text.contains("is the generator server running"), "{text}");
    assert_eq!(artifacts(&c).len(), before, "a failed task registers nothing");
    let _ = zenoh::Wait::wait(session.close());
}
