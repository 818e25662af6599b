//! The cluster across hosts: the coordinator, the sim worker, the trainer and the policy
//! server each on a host of its own (Linux network namespaces on one switch, see
//! `common::net`), so every artifact and every policy call crosses a network between hosts;
//! and a host cut off from the switch mid-task, whose lease moves to another host and whose
//! late report, once its cable is back, is refused.

use std::collections::BTreeMap;
use std::process::Stdio;
use std::time::{Duration, Instant};

mod common;

use common::{Cluster, History};

/// The small pipeline, then its evaluation stage again, through the policy server `gpu1`.
fn pipeline() -> String {
    let base = common::small_pipeline("hosts");
    let eval = &base[base.find("[[stages]]\nname = \"eval\"").expect("the small pipeline's eval stage")..];
    let served = eval.replacen("name = \"eval\"", "name = \"eval-server\"", 1).replacen(
        "inputs = [\"gen2act\"]",
        "inputs = [\"gen2act\", \"eval\"]",
        1,
    );
    assert!(served.contains("eval-server") && served.contains("\"eval\"]"), "{served}");
    format!("{base}{served}placement = \"server:gpu1\"\n")
}

/// Every episode record that `stage`'s outputs hold, by (task, seed), read from the store.
fn records(
    history: &History,
    tasks: &[protocol::msg::TaskView],
    stage: &str,
) -> BTreeMap<(String, u64), serde_json::Value> {
    let mut out = BTreeMap::new();
    for t in tasks.iter().filter(|t| t.task.stage == stage) {
        for id in &t.outputs {
            // Its previews are images; its records, JSON.
            let Ok(shard) = serde_json::from_slice::<serde_json::Value>(&history.bytes(id)) else { continue };
            for e in shard["episodes"].as_array().into_iter().flatten() {
                let key = (e["task"].as_str().expect("task").to_string(), e["seed"].as_u64().expect("seed"));
                out.insert(key, e.clone());
            }
        }
    }
    out
}

#[test]
fn artifacts_and_policy_calls_cross_hosts() {
    let mut c = Cluster::on_hosts("hosts", &["coordinator", "sim", "trainer", "gpu"], &[]);
    c.add_worker_on(Some("sim"), "sim1", "sim,render", 1, &[], Stdio::null());
    c.add_worker_on(Some("trainer"), "train1", "train", 1, &[], Stdio::null());
    c.add_worker_on(Some("gpu"), "gpu1", "policy", 1, &[], Stdio::null());
    c.submit(&pipeline());
    let counts = c.wait_done("hosts", 6, Duration::from_secs(300));
    assert_eq!(counts.get("completed").copied(), Some(6), "{counts:?}");
    let o = c.g2a(&["status", "hosts", "--json"]);
    assert!(o.status.success(), "status from the coordinator's host: {}", String::from_utf8_lossy(&o.stderr));
    c.kill_coordinator();
    let history = History::open(c.store.path());
    let tasks = history.tasks("hosts");
    // Each stage ran on the host its capabilities name: the episodes crossed from the sim
    // host to the trainer's, the checkpoint from the trainer's to the sim's and the server's.
    let ran_on = |stage: &str| {
        let t = tasks.iter().find(|t| t.task.stage == stage).expect("the stage's task");
        let log = history.log(&t.task);
        log.events.iter().rev().filter(|e| e.text.starts_with("leased by")).find_map(|e| e.worker.clone())
    };
    assert_eq!(ran_on("robot").as_deref(), Some("sim1"));
    assert_eq!(ran_on("gen2act").as_deref(), Some("train1"));
    assert_eq!(ran_on("eval").as_deref(), Some("sim1"));
    // The evaluation through the server on its own host took the same actions as in process.
    let local = records(&history, &tasks, "eval");
    let served = records(&history, &tasks, "eval-server");
    assert!(!local.is_empty(), "no eval records in the store");
    assert_eq!(local.keys().collect::<Vec<_>>(), served.keys().collect::<Vec<_>>());
    for (key, a) in &local {
        let b = &served[key];
        for field in ["video_digest", "actions_digest", "steps", "success"] {
            assert_eq!(a[field], b[field], "{key:?}: {field} differs between placements:\n{a}\n{b}");
        }
    }
}

/// One task of `ms` with a 2 s heartbeat deadline, retried up to 3 times.
fn one_long_task(name: &str, ms: u64) -> String {
    format!(
        "name = \"{name}\"\n[[stages]]\nname = \"long\"\nkind = \"sleep\"\nrequires = [\"test\"]\nretries = 3\n\
         heartbeat_timeout_ms = 2000\n[stages.params]\nms = {ms}\n"
    )
}

/// The task of a one-task pipeline as the status shows it.
fn the_task(c: &Cluster, pipeline: &str) -> Option<serde_json::Value> {
    let s = c.status()?;
    let p = s["pipelines"].as_array()?.iter().find(|p| p["name"] == pipeline)?.clone();
    p["tasks"].as_array()?.first().cloned()
}

fn wait_for(c: &Cluster, pipeline: &str, what: &str, limit: Duration, ok: impl Fn(&serde_json::Value) -> bool) {
    let t = Instant::now();
    loop {
        if let Some(task) = the_task(c, pipeline)
            && ok(&task)
        {
            return;
        }
        assert!(t.elapsed() < limit, "{what} within {limit:?}: {:?}", the_task(c, pipeline));
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Cuts worker `wa`'s host off while it runs a 6 s task with a 2 s heartbeat deadline, for
/// `cut_for`; a worker `wb` on another host is started at the cut. Returns once the task is
/// completed, with the cluster, `wa`'s log file and how long the task took to move.
fn cut_off_mid_task(name: &str, cut_for: Duration) -> (Cluster, std::path::PathBuf, Duration) {
    let mut c = Cluster::on_hosts(name, &["coordinator", "a", "b"], &[]);
    let log_a = c.store.path().join("worker-a.log");
    let stderr = std::fs::File::create(&log_a).expect("worker log");
    c.add_worker_on(Some("a"), "wa", "test", 1, &[], stderr.into());
    c.submit(&one_long_task(name, 6000));
    wait_for(&c, name, "leased by wa", Duration::from_secs(30), |t| t["worker"] == "wa");
    let hosts = c.hosts.clone().expect("hosts");
    hosts.partition("a");
    let cut = Instant::now();
    c.add_worker_on(Some("b"), "wb", "test", 1, &[], Stdio::null());
    // The coordinator stops hearing wa's heartbeats (2 s deadline) and its link (1 s lease):
    // the task goes to wb as attempt 2.
    wait_for(&c, name, "re-leased to wb", Duration::from_secs(20), |t| t["worker"] == "wb" && t["attempt"] == 2);
    let moved = cut.elapsed();
    std::thread::sleep(cut_for.saturating_sub(cut.elapsed()));
    hosts.heal("a");
    wait_for(&c, name, "completed", Duration::from_secs(30), |t| t["state"] == "completed");
    (c, log_a, moved)
}

/// What the store says of the one task of `name`: its attempt, and the attempts it records
/// completing; and whether wa's outbox is empty.
fn settle(mut c: Cluster, name: &str) -> (u32, Vec<u32>) {
    let outbox = c.store.path().join("worker-wa").join("outbox");
    let mut left = worker::outbox_waiting(&outbox).expect("wa's outbox");
    let folders = std::fs::read_dir(&outbox).into_iter().flatten().flatten().filter(|e| e.path().is_dir());
    left.extend(folders.map(|e| e.file_name().to_string_lossy().into_owned()));
    assert!(left.is_empty(), "wa kept a report it cannot send: {left:?}");
    c.kill_coordinator();
    let history = History::open(c.store.path());
    let task = history.tasks(name).pop().expect("the task");
    assert_eq!(task.state, "completed");
    (task.attempt, history.completions(&task.task))
}

/// Cut off past its task's end: the attempt ends while its host is cut off, so its report
/// waits in its outbox; once the cable is back the worker sends it, and it is refused.
#[test]
fn a_partitioned_host_loses_its_lease_and_its_late_report_is_refused() {
    let (c, log_a, moved) = cut_off_mid_task("partition", Duration::from_millis(7000));
    // wa reconnects and sends its report; the coordinator refuses it (attempt 1 is fenced).
    let t = Instant::now();
    let refused = loop {
        let log = std::fs::read_to_string(&log_a).unwrap_or_default();
        if log.contains("refused the report") {
            break log;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "wa's late report was never refused; its log:\n{log}");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(refused.contains("attempt=1"), "{refused}");
    assert_eq!(settle(c, "partition"), (2, vec![2]), "a fenced attempt's result was accepted");
    eprintln!("partition: the task moved to another host {:.1} s after its host was cut off", moved.as_secs_f64());
}

/// Cut off for 3 s of its 6 s task: the worker comes back while the other host's attempt
/// holds the lease, and its heartbeats and its result meet fencing, which refuses them
/// (with fencing off, its attempt 1 completes the task under attempt 2's lease).
#[test]
fn a_host_back_from_a_partition_is_fenced_while_another_holds_its_task() {
    let (c, _, _) = cut_off_mid_task("fenced", Duration::from_millis(3000));
    assert_eq!(settle(c, "fenced"), (2, vec![2]), "a fenced attempt's result was accepted");
}

/// A worker on a slow uplink (5 MB/s) uploads a 40 MB output after its executor returns,
/// for about 8 s: four times the task's 2 s heartbeat deadline, and longer than the
/// worker's stall check (no progress for two deadlines stops an attempt's heartbeats, for an
/// executor that hangs). The upload is not the executor: its heartbeats go on, the attempt
/// keeps its lease, and the task completes on its first attempt.
#[test]
fn a_slow_upload_keeps_its_lease() {
    let mut c = Cluster::on_hosts("upload", &["coordinator", "slow"], &[]);
    c.hosts.clone().expect("hosts").limit("slow", "40mbit");
    c.add_worker_on(Some("slow"), "w", "test", 1, &[], Stdio::null());
    let t = Instant::now();
    c.submit(
        "name = \"upload\"\n[[stages]]\nname = \"big\"\nkind = \"big_output\"\nrequires = [\"test\"]\nretries = 0\n\
         heartbeat_timeout_ms = 2000\n[stages.params]\nbytes = 40000000\n",
    );
    let counts = c.wait_done("upload", 1, Duration::from_secs(120));
    let took = t.elapsed();
    let task = the_task(&c, "upload");
    assert_eq!(counts.get("completed").copied(), Some(1), "{task:?}");
    assert_eq!(task.as_ref().map(|t| t["attempt"].clone()), Some(serde_json::json!(1)));
    assert!(took > Duration::from_secs(5), "the upload took {took:?}: the link was not slow, so this tested nothing");
}
