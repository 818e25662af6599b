//! Policy placement: the same evaluation with the policy in the sim worker's process and on
//! a policy-server worker (capability `policy`) serving two sim workers over Zenoh gives the
//! same actions on every seed; a chain runs through the server too, a stage that names a
//! server nobody runs fails with the reason, and one that reads the actions as the bins'
//! means (`decode = "mean"`) runs in process under a policy name of its own.

use std::collections::BTreeMap;
use std::time::Duration;

mod common;

use common::{Cluster, http_get};

/// The common small pipeline (its `eval` stage in process, here on two tasks), then the
/// same evaluation through the server, a chain through it, and one pointing at nobody.
fn pipeline() -> String {
    let base = common::small_pipeline("placement")
        .replace("tasks = [\"push_block\"]\nepisodes = 1", "tasks = [\"push_block\", \"pick_block\"]\nepisodes = 1");
    base + SERVED
}

const SERVED: &str = r#"
# After the local run: two shards at once, one on each sim worker, both served by gpu1.
[[stages]]
name = "eval-server"
kind = "eval"
inputs = ["gen2act", "eval"]
shards = 2
requires = ["sim", "render"]
[stages.params]
levels = ["MG"]
tasks = ["push_block", "pick_block"]
episodes = 1
size = 64
frames = 8
placement = "server:gpu1"
[[stages]]
name = "chain-server"
kind = "chain"
inputs = ["gen2act", "eval-server"]
requires = ["sim", "render"]
[stages.params]
activities = ["clear_table"]
episodes = 1
size = 64
frames = 8
placement = "server:gpu1"
[[stages]]
name = "eval-mean"
kind = "eval"
inputs = ["gen2act", "eval"]
requires = ["sim", "render"]
[stages.params]
levels = ["MG"]
tasks = ["push_block", "pick_block"]
episodes = 1
size = 64
frames = 8
decode = "mean"
[[stages]]
name = "eval-nobody"
kind = "eval"
inputs = ["gen2act", "chain-server"]
requires = ["sim", "render"]
retries = 0
[stages.params]
levels = ["MG"]
tasks = ["push_block"]
episodes = 1
size = 64
frames = 8
placement = "server:nobody"
policy_timeout_secs = 2
"#;

/// Every eval record of `stage`, by (task, seed).
fn records(addr: &str, stage: &str) -> BTreeMap<(String, u64), serde_json::Value> {
    let (_, list) = http_get(addr, "/api/outputs?kind=eval");
    let list: Vec<serde_json::Value> = serde_json::from_str(&list).expect("outputs");
    let mut out = BTreeMap::new();
    for o in list.iter().filter(|o| o["task"]["stage"] == stage) {
        let (status, body) = http_get(addr, &format!("/api/json/{}", o["id"].as_str().expect("id")));
        if !status.contains("200") {
            continue; // a preview
        }
        let shard: serde_json::Value = serde_json::from_str(&body).expect("eval.json");
        for e in shard["episodes"].as_array().expect("episodes") {
            let key = (e["task"].as_str().expect("task").to_string(), e["seed"].as_u64().expect("seed"));
            out.insert(key, e.clone());
        }
    }
    out
}

#[test]
fn server_placement_gives_the_same_actions_as_in_process_placement() {
    let mut c = Cluster::new("placement");
    c.add_worker_with("sim1", "sim,render,train", 1);
    c.add_worker_with("sim2", "sim,render", 1);
    c.add_worker_with("gpu1", "policy", 1);
    c.submit(&pipeline());
    // 4 data and training tasks, 1 + 2 + 1 evals, 1 chain, and the eval that finds no server.
    let counts = c.wait_done("placement", 10, Duration::from_secs(300));
    assert_eq!(counts.get("failed").copied(), Some(1), "{counts:?}");
    let addr = format!("127.0.0.1:{}", c.http_port);
    let local = records(&addr, "eval");
    let served = records(&addr, "eval-server");
    assert_eq!(local.len(), 2, "{local:?}");
    assert_eq!(local.keys().collect::<Vec<_>>(), served.keys().collect::<Vec<_>>());
    for (key, a) in &local {
        let b = &served[key];
        for field in ["video_digest", "actions_digest", "steps", "reason", "success"] {
            assert_eq!(a[field], b[field], "{key:?}: {field} differs between placements:\n{a}\n{b}");
        }
        assert_eq!(a["actions_digest"].as_str().map(str::len), Some(64));
    }
    // Mean decoding: the same episodes and videos, other actions, under a policy name of its own.
    let mean = records(&addr, "eval-mean");
    assert_eq!(mean.keys().collect::<Vec<_>>(), local.keys().collect::<Vec<_>>());
    for (key, a) in &local {
        let m = &mean[key];
        assert_eq!((a["policy"].as_str(), m["policy"].as_str()), (Some("gen2act"), Some("gen2act@mean")), "{m}");
        assert_eq!(a["video_digest"], m["video_digest"], "{key:?}: the video differs");
        assert_ne!(a["actions_digest"], m["actions_digest"], "{key:?}: mean decoding took the same actions");
    }
    // The server did the work, in batches.
    let o = c.g2a(&["workers", "--json"]);
    let workers: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).expect("workers");
    let gpu = workers.iter().find(|w| w["info"]["worker"] == "gpu1").expect("gpu1");
    let metrics_addr = gpu["info"]["metrics_addr"].as_str().expect("metrics address");
    let (_, text) = http_get(metrics_addr, "/metrics");
    let batches = common::metric(&text, "g2a_policy_server_batch_size_count", "").expect("the batch histogram");
    assert!(batches >= 10.0, "the server answered {batches} batches");
    // The chain ran on the server, and the stage pointing at nobody says why it failed.
    let o = c.g2a(&["status", "placement", "--json"]);
    let status = String::from_utf8_lossy(&o.stdout);
    assert!(status.contains("policy server `nobody` did not answer"), "{status}");
    let (_, chains) = http_get(&addr, "/api/outputs?kind=chain");
    assert!(chains.contains("chain-server"), "{chains}");
    // A call without the cluster's token is refused: the server loads and computes nothing
    // for a peer outside the cluster.
    let peer = c.peer();
    let call = protocol::msg::PolicyRequest {
        token: protocol::Token::new("wrong-token-456"),
        call: protocol::msg::PolicyCall::End { episode: "rogue-1".into() },
    };
    let key = protocol::msg::keys::policy_server(&c.cluster, "gpu1");
    let reply = common::Cluster::ask(&peer, &key, protocol::msg::encode_with_bytes(&call, &[])).expect("an answer");
    match protocol::msg::decode::<protocol::msg::PolicyAnswer>(&reply).expect("answer") {
        protocol::msg::PolicyAnswer::Refused { episode, reason } => {
            assert!(episode == "rogue-1" && reason.contains("cluster's token"), "{reason}")
        }
        other => panic!("a call without the token was served: {other:?}"),
    }
    let _ = zenoh::Wait::wait(peer.close());
}
