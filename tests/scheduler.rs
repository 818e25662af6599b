//! End-to-end tests of the scheduler over Zenoh: real coordinator and worker processes on
//! loopback, free ports, multicast scouting off.

use std::process::Command;
use std::time::{Duration, Instant};

mod common;

use common::{Cluster, TOKEN, free_port, http_get, signal};
use protocol::msg::keys;

#[test]
fn a_200_task_pipeline_survives_a_killed_worker_and_a_killed_coordinator() {
    let mut c = Cluster::new("kill");
    for i in 0..3 {
        c.add_worker(&format!("w{i}"), "test");
    }
    c.submit(&common::work_then_reduce("big", 200, 40));
    // Mid-pipeline: SIGKILL a worker while it holds tasks.
    let t = Instant::now();
    while c.counts("big").get("completed").copied().unwrap_or(0) < 30 {
        assert!(t.elapsed() < Duration::from_secs(60), "no progress: {:?}", c.counts("big"));
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut victim = c.workers.remove(0);
    let _ = victim.kill();
    let _ = victim.wait();
    let tasks_of = |s: &serde_json::Value| -> Vec<serde_json::Value> {
        s["pipelines"][0]["tasks"].as_array().expect("the status lists the tasks").clone()
    };
    // Then SIGKILL the coordinator, and restart it on the same store and port.
    while c.counts("big").get("completed").copied().unwrap_or(0) < 80 {
        assert!(t.elapsed() < Duration::from_secs(90), "no progress: {:?}", c.counts("big"));
        std::thread::sleep(Duration::from_millis(50));
    }
    let done_before: std::collections::BTreeMap<String, (serde_json::Value, serde_json::Value)> =
        tasks_of(&c.status().expect("status"))
            .into_iter()
            .filter(|t| t["state"] == "completed")
            .map(|t| (t["name"].as_str().expect("name").to_string(), (t["attempt"].clone(), t["outputs"].clone())))
            .collect();
    let before = done_before.len() as u64;
    c.kill_coordinator();
    std::thread::sleep(Duration::from_millis(300));
    c.start_coordinator();
    let after_restart = c.counts("big").get("completed").copied().unwrap_or(0);
    assert!(after_restart >= before, "completed tasks were lost: {before} before the kill, {after_restart} after");
    let counts = c.wait_done("big", 201, Duration::from_secs(120));
    assert_eq!(counts.get("completed").copied(), Some(201), "{counts:?}");
    // Every output is in the store, intact, exactly once.
    let s = c.status().expect("status");
    let tasks = tasks_of(&s);
    assert_eq!(tasks.len(), 201);
    // The dead worker's tasks ran again; what had completed before the coordinator's kill
    // was not run again (same attempt, same outputs).
    let by_name: std::collections::BTreeMap<&str, &serde_json::Value> =
        tasks.iter().map(|t| (t["name"].as_str().expect("name"), t)).collect();
    let requeued = tasks
        .iter()
        .filter(|t| t["error"].as_str().is_some_and(|e| e.contains("worker w0 was lost")))
        .filter(|t| t["attempt"].as_u64() >= Some(2))
        .count();
    assert!(requeued >= 1, "no task of the killed worker was requeued and run again");
    for (name, (attempt, outputs)) in &done_before {
        let t = by_name[name.as_str()];
        assert_eq!((&t["attempt"], &t["outputs"]), (attempt, outputs), "{name} changed after the restart");
    }
    // The outputs are small, so they came inside the reports and live in the database: the
    // kill -9 of the coordinator lost none that a completion named.
    let o = c.g2a(&["artifacts", "ls", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let list: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let ids: std::collections::BTreeSet<String> =
        list.as_array().expect("list").iter().map(|a| a["id"].as_str().expect("id").to_string()).collect();
    assert_eq!(list.as_array().expect("list").len(), 201, "each artifact listed once");
    // The reduce task downloaded all 200 work outputs before it completed.
    assert_eq!(ids.len(), 201, "one artifact per task (task ids differ, so outputs do)");
    let some = ids.iter().next().expect("an artifact");
    let out = c.store.path().join("one.bin");
    let o = c.g2a(&["artifacts", "get", some, "--out", out.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(&protocol::ArtifactId::of(&std::fs::read(&out).expect("read")).to_string(), some);
}

#[test]
fn a_stopped_worker_is_detected_and_its_task_finishes_elsewhere() {
    let mut c = Cluster::new("stop");
    let slow = c.add_worker("slow", "test");
    c.submit(
        "name = \"one\"\n[[stages]]\nname = \"a\"\nkind = \"sleep\"\nrequires = [\"test\"]\nheartbeat_timeout_ms = 30000\n[stages.params]\nms = 4000\n",
    );
    let t = Instant::now();
    while c.counts("one").get("leased").copied().unwrap_or(0) == 0 {
        assert!(t.elapsed() < Duration::from_secs(20), "never leased");
        std::thread::sleep(Duration::from_millis(50));
    }
    signal(&c.workers[slow], "-STOP");
    // The heartbeat deadline is 30 s: only the Zenoh link lease (1 s) can catch it this fast.
    c.add_worker("healthy", "test");
    let counts = c.wait_done("one", 1, Duration::from_secs(20));
    assert_eq!(counts.get("completed").copied(), Some(1));
    let s = c.status().expect("status");
    let task = s["pipelines"][0]["tasks"][0].clone();
    assert_eq!(task["attempt"], 2, "{task}");
    assert!(t.elapsed() < Duration::from_secs(20));
    // Woken, the stopped worker finishes attempt 1 and reports it: fencing refuses the stale
    // report, and the task keeps attempt 2's outputs.
    let stale = || {
        let (_, text) = common::http_get(&format!("127.0.0.1:{}", c.http_port), "/metrics");
        common::metric(&text, "g2a_stale_reports_refused_total", "").unwrap_or(0.0)
    };
    let before = stale();
    signal(&c.workers[slow], "-CONT");
    let t = Instant::now();
    while stale() <= before {
        assert!(
            // A loaded host (the nemesis beside it) can take long to reconnect the woken worker.
            t.elapsed() < Duration::from_secs(45),
            "the woken worker's stale heartbeats and report were never refused"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let s = c.status().expect("status");
    let after = &s["pipelines"][0]["tasks"][0];
    assert_eq!(
        (&after["attempt"], &after["outputs"], &after["state"]),
        (&task["attempt"], &task["outputs"], &task["state"])
    );
    let o = c.g2a(&["logs", "one@1/a/0"]);
    let log = String::from_utf8_lossy(&o.stdout);
    assert_eq!(log.matches("completed:").count(), 1, "one completion only: {log}");
}

#[test]
fn a_hung_task_whose_worker_lives_loses_its_lease_by_its_heartbeats_stopping() {
    // `hang` makes no progress: the worker stops heartbeating it after six heartbeat periods
    // (its stall check), so the lease runs out although the worker and its link are alive.
    let mut c = Cluster::new("hung");
    c.add_worker_with("w", "test", 1);
    c.submit(
        "name = \"hung\"\n[[stages]]\nname = \"a\"\nkind = \"hang\"\nrequires = [\"test\"]\nretries = 1\nheartbeat_timeout_ms = 1500\n[stages.params]\nsecs = 3600\n",
    );
    // w's one slot stays busy with the hung executor: the retry runs on another worker.
    c.add_worker_with("h", "test", 1);
    let counts = c.wait_done("hung", 1, Duration::from_secs(40));
    assert_eq!(counts.get("failed").copied(), Some(1), "{counts:?}");
    let o = c.g2a(&["logs", "hung@1/a/0"]);
    let log = String::from_utf8_lossy(&o.stdout);
    assert_eq!(log.matches("lease expired: no heartbeat").count(), 2, "{log}");
    assert!(log.contains("leased by w") && log.contains("leased by h"), "{log}");
    // Both workers are alive all along: the leases ran out by their heartbeats alone.
    let o = c.g2a(&["workers", "--json"]);
    let workers: serde_json::Value = serde_json::from_slice(&o.stdout).expect("workers");
    assert_eq!(workers.as_array().map(Vec::len), Some(2), "{workers}");
}

#[test]
fn an_input_used_by_many_tasks_crosses_the_network_once_per_worker() {
    // One 200 KB output (too big to ride in a report, so it is a chunked upload) read by
    // six tasks on one worker: downloaded once, then served from the worker's cache.
    let mut c = Cluster::new("lazy");
    c.add_worker_with("w", "test", 1);
    c.submit(
        "name = \"lazy\"\n[[stages]]\nname = \"a\"\nkind = \"big_output\"\nrequires = [\"test\"]\n[stages.params]\nbytes = 200000\n[[stages]]\nname = \"b\"\nkind = \"echo\"\nshards = 6\ninputs = [\"a\"]\nrequires = [\"test\"]\n",
    );
    let counts = c.wait_done("lazy", 7, Duration::from_secs(30));
    assert_eq!(counts.get("completed").copied(), Some(7), "{counts:?}");
    let o = c.g2a(&["workers", "--json"]);
    let workers: serde_json::Value = serde_json::from_slice(&o.stdout).expect("workers");
    let addr = workers[0]["info"]["metrics_addr"].as_str().expect("the worker's metrics address").to_string();
    let (_, text) = common::http_get(&addr, "/metrics");
    let value = |name: &str| -> f64 {
        common::metric(&text, name, "").unwrap_or_else(|| panic!("no {name} in the worker's /metrics"))
    };
    assert_eq!(value("g2a_worker_cache_misses_total"), 1.0, "the input was downloaded more than once");
    assert_eq!(value("g2a_worker_cache_hits_total"), 5.0);
    assert!(value("g2a_worker_artifact_bytes_in_total") >= 200_000.0);
    assert!(value("g2a_worker_artifact_bytes_in_total") < 400_000.0, "the input's bytes crossed twice");
}

#[test]
fn resubmission_is_served_from_the_cache_and_tokens_are_checked() {
    // gc keeps nothing for its age here: what it keeps, it keeps because it is referenced.
    let mut c = Cluster::with_coordinator_args("cache", &["--gc-min-age-secs", "0"]);
    c.add_worker("w", "test");
    let spec = "name = \"p\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = 5\nrequires = [\"test\"]\n[[stages]]\nname = \"b\"\nkind = \"echo\"\ninputs = [\"a\"]\nrequires = [\"test\"]\n";
    c.submit(spec);
    c.wait_done("p", 6, Duration::from_secs(30));
    assert!(c.submit(spec).contains("unchanged"));
    let changed = spec.replace("inputs = [\"a\"]", "inputs = [\"a\"]\nparams = { salt = 1 }");
    let out = c.submit(&changed);
    assert!(out.contains("(5 tasks from the cache)"), "{out}");
    c.wait_done("p", 6, Duration::from_secs(30));
    // The status names every task's outputs, those of the tasks served from the cache too
    // (`g2a report` reads the current revision's eval outputs from it).
    let s = c.status().expect("status");
    let tasks = s["pipelines"][0]["tasks"].as_array().expect("tasks");
    assert_eq!(tasks.iter().filter(|t| t["cached"] == true).count(), 5, "{s}");
    assert!(tasks.iter().all(|t| t["outputs"].as_array().is_some_and(|o| o.len() == 1)), "{s}");
    // A wrong token is refused, and changes nothing.
    let f = c.store.path().join("again.toml");
    std::fs::write(&f, spec).expect("write");
    let o = c.g2a(&["submit", f.to_str().expect("utf8"), "--token", "wrong-token"]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("wrong cluster token") && !e.contains("wrong-token"), "{e}");
    let o = c.g2a(&["cancel", "nope", "--token", TOKEN]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("nope"));

    // Artifacts: 5 outputs of `a`, and one `b` output per revision.
    let o = c.g2a(&["artifacts", "ls", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let list: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let list = list.as_array().expect("list");
    assert_eq!(list.len(), 7, "{list:?}");
    let id = list[0]["id"].as_str().expect("id").to_string();
    let out = c.store.path().join("got.bin");
    let o = c.g2a(&["artifacts", "get", &id, "--out", out.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(protocol::ArtifactId::of(&std::fs::read(&out).expect("read")).to_string(), id);
    // An upload that nothing references, beside the pipeline's outputs, which both revisions'
    // tasks reference: gc removes the one and keeps the other seven.
    let stray = b"referenced by nothing".to_vec();
    let stray_id = protocol::ArtifactId::of(&stray);
    let put = protocol::msg::BlobPut {
        upload: "stray".into(),
        id: stray_id.clone(),
        offset: 0,
        total: stray.len() as u64,
        grant: protocol::msg::UploadGrant::Token(protocol::Token::new(TOKEN)),
    };
    let peer = c.peer();
    let key = protocol::msg::keys::blob_put(&c.cluster);
    let reply = Cluster::ask(&peer, &key, protocol::msg::encode_with_bytes(&put, &stray)).expect("an answer");
    assert_eq!(protocol::msg::decode::<protocol::msg::BlobPutReply>(&reply), Ok(protocol::msg::BlobPutReply::Stored));
    let _ = zenoh::Wait::wait(peer.close());
    let o = c.g2a(&["artifacts", "gc", "--token", TOKEN]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("removed 1 artifacts"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = c.g2a(&["artifacts", "ls", "--json"]);
    let left: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let left: Vec<&str> = left.as_array().expect("list").iter().map(|a| a["id"].as_str().expect("id")).collect();
    assert_eq!(left.len(), 7, "{left:?}");
    assert!(!left.contains(&stray_id.as_str()), "the stray upload survived gc");
    let o = c.g2a(&["workers", "--json"]);
    let workers: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert!(workers.as_array().expect("workers").iter().any(|w| w["info"]["worker"] == "w"), "{workers}");
}

#[test]
fn commands_fail_clearly_without_a_coordinator() {
    let port = free_port();
    let t = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_g2a"))
        .args(["status", "--cluster", "nobody", "--connect", &format!("tcp/127.0.0.1:{port}"), "--timeout", "2"])
        .output()
        .expect("g2a");
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("no coordinator of cluster `nobody`") && e.contains(&port.to_string()), "{e}");
    assert!(t.elapsed() < Duration::from_secs(15));
}

#[test]
fn a_long_task_resumes_from_its_checkpoint_after_its_worker_is_killed() {
    let mut c = Cluster::new("ckpt");
    c.add_worker("first", "test");
    c.submit(
        "name = \"train\"\n[[stages]]\nname = \"run\"\nkind = \"count\"\nrequires = [\"test\"]\nretries = 2\n[stages.params]\nsteps = 60\nms = 50\nevery = 5\n",
    );
    // Wait until the first worker has checkpointed at least once, then kill it.
    let t = Instant::now();
    loop {
        let o = c.g2a(&["logs", "train@1/run/0", "--json"]);
        if o.status.success() {
            let log: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
            let checkpointed = log["events"]
                .as_array()
                .is_some_and(|e| e.iter().any(|e| e["text"].as_str().is_some_and(|t| t.starts_with("checkpoint "))));
            if checkpointed {
                break;
            }
        }
        assert!(t.elapsed() < Duration::from_secs(30), "the task never checkpointed");
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut first = c.workers.remove(0);
    let _ = first.kill();
    let _ = first.wait();
    c.add_worker("second", "test");
    let counts = c.wait_done("train", 1, Duration::from_secs(60));
    assert_eq!(counts.get("completed").copied(), Some(1), "{counts:?}");
    let o = c.g2a(&["logs", "train@1/run/0", "--json"]);
    let log: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let texts: Vec<String> = log["events"]
        .as_array()
        .expect("events")
        .iter()
        .map(|e| e["text"].as_str().unwrap_or("").to_string())
        .collect();
    assert!(texts.iter().any(|t| t.contains("worker first was lost")), "{texts:?}");
    assert!(texts.iter().any(|t| t.starts_with("leased by second, resuming from checkpoint")), "{texts:?}");
    // The output records where the second attempt started: not from scratch.
    let s = c.status().expect("status");
    let task = &s["pipelines"][0]["tasks"][0];
    assert_eq!(task["attempt"], 2, "{task}");
    let o = c.g2a(&["artifacts", "ls", "--json"]);
    let list: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let out = list
        .as_array()
        .expect("list")
        .iter()
        .find(|a| a["producer"].is_object())
        .and_then(|a| a["id"].as_str())
        .expect("the output has a producer")
        .to_string();
    let file = c.store.path().join("count.txt");
    let o = c.g2a(&["artifacts", "get", &out, "--out", file.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&file).expect("read");
    let from: u64 =
        text.lines().find_map(|l| l.strip_prefix("resumed_from=")).and_then(|v| v.parse().ok()).expect("resumed_from");
    assert!(from >= 5 && from.is_multiple_of(5), "resumed from step {from}: {text}");
    let o = c.g2a(&["artifacts", "lineage", &out, "--json"]);
    let l: serde_json::Value = serde_json::from_slice(&o.stdout).expect("lineage json");
    assert_eq!((l["kind"].as_str(), l["attempt"].as_u64()), (Some("count"), Some(2)), "{l}");
}

#[test]
fn logs_workers_and_metrics_describe_the_cluster() {
    // A runtime check, so that the rest of this file still runs without the feature.
    if !cfg!(feature = "faults") {
        panic!("this test runs the `fail_n` executor: build with `--features faults` (make test does)");
    }
    let mut c = Cluster::new("obs");
    c.add_worker("w", "test");
    c.submit(
        "name = \"flaky\"\n[[stages]]\nname = \"a\"\nkind = \"fail_n\"\nshards = 2\nrequires = [\"test\"]\n[stages.params]\nn = 1\n[[stages]]\nname = \"b\"\nkind = \"echo\"\ninputs = [\"a\"]\nrequires = [\"test\"]\n",
    );
    c.wait_done("flaky", 3, Duration::from_secs(30));
    let o = c.g2a(&["watch", "flaky", "--interval-ms", "100"]);
    assert!(o.status.success(), "watch of a finished pipeline returns: {}", String::from_utf8_lossy(&o.stderr));
    let o = c.g2a(&["watch", "nope"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no pipeline named `nope`"));
    let o = c.g2a(&["logs", "flaky@1/a/0"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    for needle in ["leased by w", "fails on purpose", "retry in", "completed: 1 artifacts"] {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
    let o = c.g2a(&["logs", "flaky@1/zzz/0"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no task flaky@1/zzz/0"));
    let o = c.g2a(&["logs", "not-a-task"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("pipeline@revision/stage/shard"));

    // The worker announced what it is, including where its metrics are.
    let o = c.g2a(&["workers", "--json"]);
    let workers: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let w = &workers[0]["info"];
    assert_eq!((w["worker"].as_str(), w["slots"].as_u64()), (Some("w"), Some(2)), "{workers}");
    assert!(w["kinds"].as_array().expect("kinds").iter().any(|k| k == "fail_n"), "{workers}");
    let worker_metrics = w["metrics_addr"].as_str().expect("metrics address").to_string();
    assert!(workers[0].get("problem").is_none(), "{workers}");

    // A worker of another build (wire version 2) is listed with why it gets no work.
    let mut zc = zenoh::Config::default();
    zc.insert_json5("mode", "\"client\"").expect("mode");
    zc.insert_json5("connect/endpoints", &format!("[\"{}\"]", c.endpoint)).expect("connect");
    zc.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
    let session = zenoh::Wait::wait(zenoh::open(zc)).expect("open");
    let old = r#"{"v":2,"body":{"worker":"old","capabilities":["test"],"slots":1,"gpus":0,"metrics_addr":null,"version":"0.0.9","kinds":["echo"]}}"#;
    let info = zenoh::Wait::wait(session.declare_queryable(keys::worker_info(&c.cluster, "old"))).expect("queryable");
    std::thread::spawn(move || {
        while let Ok(q) = info.recv() {
            let _ = zenoh::Wait::wait(q.reply(q.key_expr().clone(), old));
        }
    });
    let token = zenoh::Wait::wait(session.liveliness().declare_token(keys::worker(&c.cluster, "old"))).expect("token");
    let deadline = Instant::now() + Duration::from_secs(20);
    let problem = loop {
        let o = c.g2a(&["workers", "--json"]);
        let list: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
        let found = list.as_array().expect("list").iter().find(|w| w["info"]["worker"] == "old").cloned();
        if let Some(p) = found.as_ref().and_then(|w| w["problem"].as_str()) {
            break p.to_string();
        }
        assert!(Instant::now() < deadline, "the old worker is not listed with its problem: {list}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        problem.contains("wire version 2") && problem.contains("run the same gen2act version on every host"),
        "{problem}"
    );
    let o = c.g2a(&["workers"]);
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("problem") && table.contains("wire version 2"), "{table}");
    drop(token);
    let _ = zenoh::Wait::wait(session.close());

    let coord = format!("127.0.0.1:{}", c.http_port);
    let (status, body) = http_get(&coord, "/metrics");
    assert!(status.contains("200"), "{status}");
    for name in [
        "g2a_tasks{",
        "g2a_task_duration_seconds_bucket",
        "g2a_task_retries_total",
        "g2a_workers_alive",
        "g2a_store_commit_seconds_bucket",
        "g2a_artifact_bytes_in_total",
    ] {
        assert!(body.contains(name), "{name} missing from /metrics");
    }
    assert!(body.contains("g2a_tasks{kind=\"fail_n\",state=\"completed\",cluster=\"obs-"), "{body}");
    assert!(body.lines().any(|l| l.starts_with("g2a_task_retries_total") && l.ends_with(" 2")), "two retries");
    let (_, sd) = http_get(&coord, "/sd");
    let sd: serde_json::Value = serde_json::from_str(&sd).expect("sd json");
    assert_eq!(sd[0]["targets"][0].as_str(), Some(worker_metrics.as_str()), "{sd}");
    let (status, body) = http_get(&worker_metrics, "/metrics");
    assert!(status.contains("200"), "{status}");
    assert!(body.contains("g2a_worker_tasks_total{kind=\"fail_n\",outcome=\"failed\"} 2"), "{body}");
    assert!(body.contains("g2a_worker_cache_misses_total"), "{body}");
    assert!(body.contains("g2a_worker_queued_leases"), "{body}");
}

#[test]
fn failures_are_retried_by_kind_and_every_attempt_log_line_names_its_task() {
    if !cfg!(feature = "faults") {
        panic!("this test runs the `fail_n` executor: build with `--features faults` (make test does)");
    }
    let mut c = Cluster::new("kinds");
    let log_path = c.store.path().join("worker-w.log");
    let log = std::fs::File::create(&log_path).expect("log");
    c.add_worker_logging("w", "test", 2, &["--log-format", "json"], log.into());
    c.submit(
        "name = \"kinds\"\n[[stages]]\nname = \"bad\"\nkind = \"fail_n\"\nretries = 3\nrequires = [\"test\"]\n[stages.params]\nn = 5\nbad_input = true\n[[stages]]\nname = \"flaky\"\nkind = \"fail_n\"\nretries = 3\nrequires = [\"test\"]\n[stages.params]\nn = 1\n",
    );
    let counts = c.wait_done("kinds", 2, Duration::from_secs(30));
    assert_eq!((counts.get("failed"), counts.get("completed")), (Some(&1), Some(&1)), "{counts:?}");
    // Bad input fails at once, with its retries unspent; an executor's failure is retried.
    let o = c.g2a(&["logs", "kinds@1/bad/0"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("not retried (bad input") && !text.contains("retry in"), "{text}");
    let o = c.g2a(&["logs", "kinds@1/flaky/0"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("attempt failed (executor)") && text.contains("retry in"), "{text}");
    // The worker's JSON lines: each attempt's lines carry its task, attempt, worker and stage.
    let worker_log = std::fs::read_to_string(&log_path).expect("worker log");
    let mut attempt_lines = std::collections::BTreeSet::new();
    for line in worker_log.lines().filter(|l| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        if v["target"] != "worker::task" {
            continue;
        }
        let span = &v["span"];
        assert_eq!(span["worker"], "w", "{line}");
        let task = span["task"].as_str().unwrap_or_else(|| panic!("no task in {line}"));
        assert!(span["attempt"].as_u64().is_some() && span["stage"].is_string(), "{line}");
        attempt_lines.insert((task.to_string(), span["attempt"].as_u64().unwrap_or(0)));
    }
    for want in [("kinds@1/bad/0", 1), ("kinds@1/flaky/0", 1), ("kinds@1/flaky/0", 2)] {
        assert!(attempt_lines.contains(&(want.0.to_string(), want.1)), "{want:?} not in {attempt_lines:?}");
    }
}

/// A peer standing in for a worker whose replies are lost: every call is made twice.
#[test]
fn a_call_sent_again_after_a_lost_reply_gets_the_first_answer_and_a_worker_holds_at_most_its_slots() {
    use protocol::msg::{
        self, Ack, InlineOutput, LeaseReply, LeaseRequest, Outcome, Report, ReportCall, ReportItem, ReportReply,
    };
    use protocol::{ArtifactId, Capability, Token};
    let c = Cluster::new("again");
    c.submit("name = \"again\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = 3\nrequires = [\"test\"]\n");
    let (peer, cl) = (c.peer(), c.cluster.clone());
    let request = |request: u64| LeaseRequest {
        worker: "raw".into(),
        capabilities: vec![Capability::Test],
        slots: 1,
        token: Token::new(TOKEN),
        request,
        capacity: 1,
    };
    let lease = |r: &LeaseRequest| {
        let reply = Cluster::ask(&peer, &keys::lease(&cl), msg::encode(r)).expect("an answer");
        msg::decode::<LeaseReply>(&reply).expect("a lease reply")
    };
    let LeaseReply::Granted(first) = lease(&request(11)) else { panic!("no lease") };
    let LeaseReply::Granted(again) = lease(&request(11)) else { panic!("the request asked again got no lease") };
    assert_eq!(again, first, "the request asked again got another lease");
    let [first] = &first[..] else { panic!("one slot asked, {} leases granted", first.len()) };
    // One slot, one lease: a new request while it is held gets none.
    assert_eq!(lease(&request(12)), LeaseReply::NoWork);
    // Its report, with the next request riding on it, sent twice.
    let bytes = b"raw output".to_vec();
    let id = ArtifactId::of(&bytes);
    let call = ReportCall {
        reports: vec![ReportItem {
            report: Report {
                worker: "raw".into(),
                task: first.task.clone(),
                attempt: first.attempt,
                secret: first.secret.clone(),
                outcome: Outcome::Completed(vec![id.clone()]),
                log: Vec::new(),
            },
            inline: vec![InlineOutput { id, len: bytes.len() as u64 }],
        }],
        next: Some(request(13)),
    };
    let report = || {
        let reply = Cluster::ask(&peer, &keys::report(&cl), msg::encode_with_bytes(&call, &bytes)).expect("an answer");
        msg::decode::<ReportReply>(&reply).expect("a report reply")
    };
    let (one, two) = (report(), report());
    assert_eq!(one.acks, vec![Ack::Ok]);
    assert_eq!(two, one, "the report sent again was answered otherwise");
    let Some(LeaseReply::Granted(next)) = &one.next else { panic!("no next lease: {one:?}") };
    assert!(next.len() == 1 && next[0].task != first.task, "{next:?}");
    // The store holds each lease once and the completion once.
    let s = c.status().expect("status");
    let tasks = s["pipelines"][0]["tasks"].as_array().expect("tasks");
    let attempts: u64 = tasks.iter().map(|t| t["attempt"].as_u64().expect("attempt")).sum();
    assert_eq!(attempts, 2, "two leases granted, each one attempt: {tasks:?}");
    let o = c.g2a(&["logs", &first.task.to_string(), "--json"]);
    let log: serde_json::Value = serde_json::from_slice(&o.stdout).expect("a task log");
    let completions = log["events"]
        .as_array()
        .expect("events")
        .iter()
        .filter(|e| e["text"].as_str().is_some_and(|t| t.starts_with("completed:")))
        .count();
    assert_eq!(completions, 1, "{log}");
    let m = http_get(&format!("127.0.0.1:{}", c.http_port), "/metrics").1;
    // Request 11 and the request riding on the report, each asked twice.
    assert_eq!(common::metric(&m, "g2a_repeated_calls_total", "call=\"lease\""), Some(2.0), "{m}");
    assert_eq!(common::metric(&m, "g2a_repeated_calls_total", "call=\"report\""), Some(1.0));
    assert_eq!(common::metric(&m, "g2a_lease_requests_at_capacity_total", ""), Some(1.0));
}

/// A coordinator down longer than the worker tries its reports, and the worker restarted
/// meanwhile: the finished attempts wait in the worker's outbox and count when it returns.
#[test]
fn finished_work_waits_in_the_outbox_across_a_coordinator_outage_and_a_worker_restart() {
    let mut c = Cluster::new("outbox");
    c.add_worker_with("w", "test", 3);
    // Two tasks whose outputs ride in their reports, and one whose 5 MB output must be
    // uploaded first: its upload waits in the outbox too.
    c.submit(
        "name = \"held\"\n[[stages]]\nname = \"a\"\nkind = \"sleep\"\nshards = 2\nrequires = [\"test\"]\n\
         heartbeat_timeout_ms = 5000\n[stages.params]\nms = 1500\n[[stages]]\nname = \"b\"\nkind = \"big_output\"\n\
         requires = [\"test\"]\nheartbeat_timeout_ms = 5000\n[stages.params]\nbytes = 5000000\nms = 1500\n",
    );
    let t = Instant::now();
    while c.counts("held").get("leased").copied().unwrap_or(0) < 3 {
        assert!(t.elapsed() < Duration::from_secs(30), "not leased: {:?}", c.counts("held"));
        std::thread::sleep(Duration::from_millis(20));
    }
    c.kill_coordinator();
    // The three attempts finish with no coordinator to report or upload to, and wait on disk.
    let outbox = c.store.path().join("worker-w").join("outbox");
    let waiting = || worker::outbox_waiting(&outbox).map(|w| w.len()).unwrap_or(0);
    let t = Instant::now();
    while waiting() < 3 {
        assert!(t.elapsed() < Duration::from_secs(30), "{} attempts wait in {}", waiting(), outbox.display());
        std::thread::sleep(Duration::from_millis(100));
    }
    // The big output waits as a file of its entry, not uploaded.
    let pending: Vec<_> = std::fs::read_dir(&outbox)
        .expect("the outbox")
        .flatten()
        .filter(|e| e.path().is_dir())
        .flat_map(|d| std::fs::read_dir(d.path()).into_iter().flatten().flatten())
        .map(|f| f.metadata().map(|m| m.len()).unwrap_or(0))
        .collect();
    assert_eq!(pending, vec![5_000_000], "the output to upload does not wait in the outbox");
    // The worker is killed while they wait, and comes back (same name, same folder) after
    // the coordinator does.
    let mut w = c.workers.remove(0);
    let _ = w.kill();
    let _ = w.wait();
    c.start_coordinator();
    c.add_worker_with("w", "test", 3);
    let counts = c.wait_done("held", 3, Duration::from_secs(60));
    assert_eq!(counts.get("completed").copied(), Some(3), "{counts:?}");
    let s = c.status().expect("status");
    for task in s["pipelines"][0]["tasks"].as_array().expect("tasks") {
        assert_eq!(task["attempt"], 1, "an attempt that finished was run again: {task}");
    }
    // The uploaded output is whole.
    let big = s["pipelines"][0]["tasks"].as_array().expect("tasks").iter().find(|t| t["task"]["stage"] == "b").cloned();
    let id = big.as_ref().and_then(|t| t["outputs"][0].as_str()).expect("the big output").to_string();
    let out = c.store.path().join("big.bin");
    let o = c.g2a(&["artifacts", "get", &id, "--out", out.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = std::fs::read(&out).expect("the big output");
    assert_eq!((bytes.len(), protocol::ArtifactId::of(&bytes).to_string()), (5_000_000, id));
    let t = Instant::now();
    // Nothing waits, and no output folder is left.
    let left = || {
        waiting() + std::fs::read_dir(&outbox).map(|d| d.flatten().filter(|e| e.path().is_dir()).count()).unwrap_or(0)
    };
    while left() > 0 {
        assert!(t.elapsed() < Duration::from_secs(10), "answered attempts stay in the outbox");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// gc finds what to remove, looks at the references again with reports held off, then
/// removes (held 3 s after each of the first two steps here, by `G2A_FAULT_STORE=gc_pause:3000`).
/// Two outputs are uploaded before gc looks, referenced by nothing yet. One is reported
/// while gc waits after its plan: accepted, referenced by gc's second look, and kept. The
/// other is reported while gc holds reports off: its report waits, finds its output removed,
/// and its attempt fails instead of completing on missing bytes. Without the second look the
/// first output is removed under a completed task; without the guard, the second.
#[test]
fn gc_never_removes_an_output_that_a_report_made_referenced() {
    use protocol::ArtifactId;
    use protocol::msg::{
        self, Ack, BlobPut, BlobPutReply, Lease, LeaseReply, LeaseRequest, Outcome, Report, ReportCall, ReportItem,
        ReportReply, UploadGrant,
    };
    let c = Cluster::configured("gcrace", &["--gc-min-age-secs", "0"], &[("G2A_FAULT_STORE", "gc_pause:3000")], None);
    c.submit("name = \"gcrace\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = 2\nrequires = [\"test\"]\n");
    let (peer, cl) = (c.peer(), c.cluster.clone());
    let lease = |request: u64| {
        let r = LeaseRequest {
            worker: "raw".into(),
            capabilities: vec![protocol::Capability::Test],
            slots: 1,
            token: protocol::Token::new(TOKEN),
            request,
            capacity: 2,
        };
        let reply = Cluster::ask(&peer, &keys::lease(&cl), msg::encode(&r)).expect("an answer");
        match msg::decode::<LeaseReply>(&reply).expect("a lease reply") {
            LeaseReply::Granted(mut l) if l.len() == 1 => l.remove(0),
            other => panic!("not one lease: {other:?}"),
        }
    };
    // Outputs too big to ride in a report, uploaded under their leases.
    let upload = |l: &Lease, fill: u8| {
        let bytes = vec![fill; 200_000];
        let id = ArtifactId::of(&bytes);
        let put = BlobPut {
            upload: format!("raw-{fill}"),
            id: id.clone(),
            offset: 0,
            total: bytes.len() as u64,
            grant: UploadGrant::Lease {
                worker: "raw".into(),
                task: l.task.clone(),
                attempt: l.attempt,
                secret: l.secret.clone(),
            },
        };
        let reply = Cluster::ask(&peer, &keys::blob_put(&cl), msg::encode_with_bytes(&put, &bytes)).expect("an answer");
        assert_eq!(msg::decode::<BlobPutReply>(&reply).expect("a put reply"), BlobPutReply::Stored);
        (id, bytes)
    };
    let report = |l: &Lease, id: &ArtifactId| {
        let call = ReportCall {
            reports: vec![ReportItem {
                report: Report {
                    worker: "raw".into(),
                    task: l.task.clone(),
                    attempt: l.attempt,
                    secret: l.secret.clone(),
                    outcome: Outcome::Completed(vec![id.clone()]),
                    log: Vec::new(),
                },
                inline: Vec::new(),
            }],
            next: None,
        };
        let reply = Cluster::ask(&peer, &keys::report(&cl), msg::encode_with_bytes(&call, &[])).expect("an answer");
        let acks = msg::decode::<ReportReply>(&reply).expect("a report reply").acks;
        acks.into_iter().next().expect("an ack")
    };
    let (first, second) = (lease(1), lease(2));
    let (kept, kept_bytes) = upload(&first, 1);
    let (removed, _) = upload(&second, 2);
    let gc = std::thread::scope(|s| {
        let gc = s.spawn(|| {
            c.command(None)
                .args(["artifacts", "gc", "--token", TOKEN, "--cluster", &c.cluster, "--connect", &c.endpoint])
                .args(["--timeout", "30"])
                .output()
                .expect("g2a")
        });
        // gc has planned (both outputs unreferenced, old enough at a minimum age of 0) and waits.
        std::thread::sleep(Duration::from_millis(1500));
        assert_eq!(report(&first, &kept), Ack::Ok);
        // gc has looked again (the first output referenced now) and holds reports off.
        std::thread::sleep(Duration::from_millis(3000));
        assert!(!gc.is_finished(), "gc did not wait: the reports did not land while it ran");
        assert_eq!(report(&second, &removed), Ack::Ok, "the report waits for gc, then counts as a failed attempt");
        gc.join().expect("gc thread")
    });
    assert!(gc.status.success(), "gc: {}", String::from_utf8_lossy(&gc.stderr));
    let said = String::from_utf8_lossy(&gc.stdout).trim().to_string();
    let out = c.store.path().join("got");
    let o = c.g2a(&["artifacts", "get", kept.as_str(), "--out", out.to_str().expect("utf8")]);
    assert!(
        o.status.success(),
        "gc ({said}) removed an output accepted while it ran: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(std::fs::read(&out).expect("the output"), kept_bytes);
    let s = c.status().expect("status");
    let task = |l: &Lease| {
        s["pipelines"][0]["tasks"]
            .as_array()
            .expect("tasks")
            .iter()
            .find(|t| t["task"]["shard"] == l.task.shard)
            .cloned()
    };
    let (a, b) = (task(&first).expect("first"), task(&second).expect("second"));
    assert_eq!(a["state"], "completed", "{a}");
    assert_ne!(b["state"], "completed", "gc ({said}) removed the output of a task it let complete: {b}");
    assert!(b["error"].as_str().is_some_and(|e| e.contains("not in the artifact store")), "{b}");
    let _ = zenoh::Wait::wait(peer.close());
}

/// A worker that holds leases ahead of its slot sends its finished attempts' reports
/// together, with the request for the next leases riding on them: one call and one commit
/// for several tasks. Each of the coordinator's commits is one call's, so a one-slot worker
/// that reported task by task would make at least one commit a task.
#[test]
fn a_worker_with_a_prefetch_reports_several_tasks_in_one_call() {
    let tasks = 300u64;
    let commits = |c: &Cluster| {
        let (_, text) = common::http_get(&format!("127.0.0.1:{}", c.http_port), "/metrics");
        common::metric(&text, "g2a_store_commit_seconds_count", "").expect("g2a_store_commit_seconds_count")
    };
    let mut c = Cluster::new("batched");
    let before = commits(&c);
    c.add_worker_logging("w", "test", 1, &["--prefetch", "8"], std::process::Stdio::null());
    c.submit(&format!(
        "name = \"batched\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = {tasks}\nrequires = [\"test\"]\n"
    ));
    let counts = c.wait_done("batched", tasks, Duration::from_secs(60));
    assert_eq!(counts.get("completed"), Some(&tasks), "{counts:?}");
    let made = commits(&c) - before;
    // The submission's commit, and at most about one for each several tasks.
    assert!(made < 0.8 * tasks as f64, "{made} commits for {tasks} tasks: the reports were not batched");
    // Every task ran once: a batch's reports are each their own attempt's.
    let s = c.status().expect("status");
    let attempts: u64 =
        s["pipelines"][0]["tasks"].as_array().expect("tasks").iter().map(|t| t["attempt"].as_u64().unwrap_or(0)).sum();
    assert_eq!(attempts, tasks, "each task leased once");
}

/// An idle worker asks for work at once when the coordinator publishes that tasks became
/// runnable, not only at its next poll: this one polls once a minute, and its tasks (a
/// submission, then a stage whose input just completed) still start within seconds.
#[test]
fn an_idle_worker_is_told_when_tasks_become_runnable() {
    let mut c = Cluster::new("told");
    c.add_worker_logging("w", "test", 1, &["--poll-ms", "60000"], std::process::Stdio::null());
    // Joined and idle: its first request found no work, so its next poll is a minute away.
    let deadline = Instant::now() + Duration::from_secs(20);
    while !String::from_utf8_lossy(&c.g2a(&["workers"]).stdout).contains("w ") {
        assert!(Instant::now() < deadline, "the worker never joined");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    let started = Instant::now();
    c.submit(
        "name = \"told\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nrequires = [\"test\"]\n[[stages]]\nname = \"b\"\nkind = \"echo\"\ninputs = [\"a\"]\nrequires = [\"test\"]\n",
    );
    let counts = c.wait_done("told", 2, Duration::from_secs(30));
    assert_eq!(counts.get("completed"), Some(&2), "{counts:?}");
    assert!(
        started.elapsed() < Duration::from_secs(20),
        "the tasks waited for the worker's poll: {:?}",
        started.elapsed()
    );
}
