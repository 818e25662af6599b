//! The `train` task kind on a real cluster: a paired dataset, then a co-trained Gen2Act
//! policy whose worker is killed after its first checkpoint; another worker resumes from it
//! and the final checkpoint loads as a policy.

use std::time::{Duration, Instant};

mod common;

use common::{Cluster, signal};

const PIPELINE: &str = r#"
name = "cotrain"
[[stages]]
name = "robot"
kind = "collect"
requires = ["sim", "render"]
[stages.params]
split = "train"
tasks = ["push_block"]
episodes = 2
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
[[stages]]
name = "generate"
kind = "generate"
inputs = ["robot", "teleop"]
requires = ["sim", "render"]
[stages.params]
frames = 8
queries = 16
[[stages]]
name = "dataset"
kind = "dataset"
inputs = ["generate"]
[[stages]]
name = "policy"
kind = "train"
inputs = ["dataset"]
requires = ["train"]
retries = 3
heartbeat_timeout_ms = 20000
[stages.params]
config = "tiny"
variant = "gen2act"
steps = 24
batch = 4
checkpoint_every = 6
mixture = [{ source = "expert", weight = 1.0 }, { source = "teleop", weight = 0.5 }]
"#;

#[test]
fn a_train_task_resumes_from_its_checkpoint_on_another_worker() {
    let mut c = Cluster::new("train");
    c.add_worker("sim", "sim,render");
    let first = c.add_worker("trainer-a", "train");
    c.submit(PIPELINE);
    // Wait for the training task's first checkpoint, then kill its worker.
    let t = Instant::now();
    loop {
        let o = c.g2a(&["logs", "cotrain@1/policy/0"]);
        let text = String::from_utf8_lossy(&o.stdout).to_string();
        if text.contains("checkpoint") {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(600), "no checkpoint in time:\n{text}");
        std::thread::sleep(Duration::from_millis(200));
    }
    signal(&c.workers[first], "-KILL");
    c.add_worker("trainer-b", "train");
    let counts = c.wait_done("cotrain", 5, Duration::from_secs(600));
    assert_eq!(counts.get("completed").copied(), Some(5), "{counts:?}");
    let o = c.g2a(&["logs", "cotrain@1/policy/0"]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(text.contains("resuming from the checkpoint of step"), "{text}");
    assert!(text.contains("trainer-b"), "{text}");

    // The outputs: the policy checkpoint and the loss curve of all 24 steps.
    let o = c.g2a(&["artifacts", "ls", "--json"]);
    let list: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).expect("json");
    let mine: Vec<&serde_json::Value> =
        list.iter().filter(|a| a["producer"]["stage"].as_str() == Some("policy")).collect();
    assert_eq!(mine.len(), 2, "{mine:?}");
    let mut policy = None;
    for a in mine {
        let id = a["id"].as_str().expect("id");
        let out = c.store.path().join(format!("out-{id}"));
        let o = c.g2a(&["artifacts", "get", id, "--out", out.to_str().expect("utf8")]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let bytes = std::fs::read(&out).expect("read");
        if bytes.starts_with(b"G2ACKPT") {
            policy = Some(out);
        } else {
            let v: serde_json::Value = serde_json::from_slice(&bytes).expect("train.json");
            let steps: Vec<u64> =
                v["history"].as_array().expect("history").iter().filter_map(|p| p["step"].as_u64()).collect();
            assert_eq!(steps, (1..=24).collect::<Vec<_>>(), "one loss point per step, none repeated");
            assert_eq!(v["demos"], 3);
        }
    }
    let p = trainer::Policy::load(&policy.expect("a checkpoint output")).expect("the final checkpoint loads");
    assert_eq!(p.meta().step, 24);
    assert_eq!(p.meta().variant_name, "gen2act");
    assert_eq!(p.meta().mixture.len(), 2);
}
