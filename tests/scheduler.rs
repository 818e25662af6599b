//! End-to-end tests of the scheduler over Zenoh: real coordinator and worker processes on
//! loopback, free ports, multicast scouting off.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const TOKEN: &str = "test-token-123";

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port()
}

struct Cluster {
    endpoint: String,
    cluster: String,
    store: tempfile::TempDir,
    coordinator: Option<Child>,
    workers: Vec<Child>,
}

impl Cluster {
    fn new(name: &str) -> Self {
        let mut c = Cluster {
            endpoint: format!("tcp/127.0.0.1:{}", free_port()),
            cluster: format!("{name}-{}", std::process::id()),
            store: tempfile::tempdir().expect("store"),
            coordinator: None,
            workers: Vec::new(),
        };
        c.start_coordinator();
        c
    }

    fn start_coordinator(&mut self) {
        let child = Command::new(env!("CARGO_BIN_EXE_g2a"))
            .args(["coordinator", "--cluster", &self.cluster, "--listen", &self.endpoint, "--token", TOKEN, "--store"])
            .arg(self.store.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("coordinator");
        self.coordinator = Some(child);
        // Ready when it answers a status call.
        let t = Instant::now();
        while self.status().is_none() {
            assert!(t.elapsed() < Duration::from_secs(20), "the coordinator did not come up");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn kill_coordinator(&mut self) {
        if let Some(mut c) = self.coordinator.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    fn add_worker(&mut self, id: &str, caps: &str) -> usize {
        let child = Command::new(env!("CARGO_BIN_EXE_g2a"))
            .args([
                "worker",
                "--cluster",
                &self.cluster,
                "--connect",
                &self.endpoint,
                "--id",
                id,
                "--caps",
                caps,
                "--slots",
                "2",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("worker");
        self.workers.push(child);
        self.workers.len() - 1
    }

    fn g2a(&self, args: &[&str]) -> std::process::Output {
        Command::new(env!("CARGO_BIN_EXE_g2a"))
            .args(args)
            .args(["--cluster", &self.cluster, "--connect", &self.endpoint, "--timeout", "3"])
            .output()
            .expect("g2a")
    }

    fn submit(&self, spec: &str) -> String {
        let f = self.store.path().join(format!("spec-{}.toml", fnv(spec)));
        std::fs::write(&f, spec).expect("spec");
        let o = self.g2a(&["submit", f.to_str().expect("utf8"), "--token", TOKEN]);
        assert!(o.status.success(), "submit failed: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    fn status(&self) -> Option<serde_json::Value> {
        let o = self.g2a(&["status", "--json"]);
        o.status.success().then(|| serde_json::from_slice(&o.stdout).ok()).flatten()
    }

    fn counts(&self, pipeline: &str) -> std::collections::BTreeMap<String, u64> {
        let s = self.status().unwrap_or_default();
        s["pipelines"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|p| p["name"] == pipeline)
            .flat_map(|p| p["counts"].as_object().cloned().unwrap_or_default())
            .map(|(k, v)| (k, v.as_u64().unwrap_or(0)))
            .collect()
    }

    fn wait_done(&self, pipeline: &str, total: u64, limit: Duration) -> std::collections::BTreeMap<String, u64> {
        let t = Instant::now();
        loop {
            let c = self.counts(pipeline);
            let done = c.get("completed").copied().unwrap_or(0) + c.get("failed").copied().unwrap_or(0);
            if done == total {
                return c;
            }
            assert!(t.elapsed() < limit, "pipeline {pipeline} stuck at {c:?}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for w in &mut self.workers {
            let _ = w.kill();
            let _ = w.wait();
        }
        self.kill_coordinator();
    }
}

fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3))
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill").args([sig, &child.id().to_string()]).status().expect("kill").success();
    assert!(ok, "kill {sig} failed");
}

const BIG: &str = r#"
name = "big"
[[stages]]
name = "work"
kind = "sleep"
shards = 200
requires = ["test"]
heartbeat_timeout_ms = 2000
[stages.params]
ms = 40
[[stages]]
name = "reduce"
kind = "echo"
inputs = ["work"]
requires = ["test"]
"#;

#[test]
fn a_200_task_pipeline_survives_a_killed_worker_and_a_killed_coordinator() {
    let mut c = Cluster::new("kill");
    for i in 0..3 {
        c.add_worker(&format!("w{i}"), "test");
    }
    c.submit(BIG);
    // Mid-pipeline: SIGKILL a worker while it holds tasks.
    let t = Instant::now();
    while c.counts("big").get("completed").copied().unwrap_or(0) < 30 {
        assert!(t.elapsed() < Duration::from_secs(60), "no progress: {:?}", c.counts("big"));
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut victim = c.workers.remove(0);
    let _ = victim.kill();
    let _ = victim.wait();
    // Then SIGKILL the coordinator, and restart it on the same store and port.
    while c.counts("big").get("completed").copied().unwrap_or(0) < 80 {
        assert!(t.elapsed() < Duration::from_secs(90), "no progress: {:?}", c.counts("big"));
        std::thread::sleep(Duration::from_millis(50));
    }
    let before = c.counts("big").get("completed").copied().unwrap_or(0);
    c.kill_coordinator();
    std::thread::sleep(Duration::from_millis(300));
    c.start_coordinator();
    let after_restart = c.counts("big").get("completed").copied().unwrap_or(0);
    assert!(after_restart >= before, "completed tasks were lost: {before} before the kill, {after_restart} after");
    let counts = c.wait_done("big", 201, Duration::from_secs(120));
    assert_eq!(counts.get("completed").copied(), Some(201), "{counts:?}");
    // Every output is in the store, intact, exactly once.
    let s = c.status().expect("status");
    let tasks = s["pipelines"][0]["tasks"].as_array().expect("tasks").clone();
    assert_eq!(tasks.len(), 201);
    let blobs = c.store.path().join("blobs").join("blobs");
    let n: usize = std::fs::read_dir(&blobs)
        .expect("blobs")
        .map(|d| std::fs::read_dir(d.expect("d").path()).expect("r").count())
        .sum();
    assert_eq!(n, 201, "one blob per task (task ids differ, so outputs do)");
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
    let task = &s["pipelines"][0]["tasks"][0];
    assert_eq!(task["attempt"], 2, "{task}");
    assert!(t.elapsed() < Duration::from_secs(20));
    signal(&c.workers[slow], "-CONT");
}

#[test]
fn resubmission_is_served_from_the_cache_and_tokens_are_checked() {
    let mut c = Cluster::new("cache");
    c.add_worker("w", "test");
    let spec = "name = \"p\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = 5\nrequires = [\"test\"]\n[[stages]]\nname = \"b\"\nkind = \"echo\"\ninputs = [\"a\"]\nrequires = [\"test\"]\n";
    c.submit(spec);
    c.wait_done("p", 6, Duration::from_secs(30));
    assert!(c.submit(spec).contains("unchanged"));
    let changed = spec.replace("inputs = [\"a\"]", "inputs = [\"a\"]\n[stages.params]\nx = 1");
    let out = c.submit(&changed);
    assert!(out.contains("(5 tasks from the cache)"), "{out}");
    c.wait_done("p", 6, Duration::from_secs(30));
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
    // Everything is still referenced (both revisions' tasks are kept), so gc keeps it all.
    let o = c.g2a(&["artifacts", "gc", "--token", TOKEN]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("removed 0 artifacts"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = c.g2a(&["workers", "--json"]);
    let workers: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert!(workers.as_array().expect("workers").iter().any(|w| w["worker"] == "w"), "{workers}");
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
