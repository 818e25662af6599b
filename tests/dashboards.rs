//! The dashboards against a live cluster: a real Prometheus (Debian's `prometheus`, installed
//! by `scripts/setup.sh`) runs the shipped `dashboards/prometheus.yml` against a coordinator
//! and two workers on loopback, finds the workers through the coordinator's service
//! discovery, and scrapes them; every Grafana dashboard imports as shipped (unique panel
//! ids, the datasource and cluster variables, a grid that fits) and queries only metric
//! names the code exports, in PromQL that Prometheus accepts and that returns data for a
//! pipeline it watched (with a retry, a refused call and a limit hit among its events).

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{Cluster, free_port, http_get};

/// The small pipeline plus 4 no-op tasks on a test worker, and a task that fails its first
/// attempt at the end (the failures annotation has a failure to show, after a `fail_n` task
/// that completed at the start made its series).
const NOOP_STAGE: &str = r#"
[[stages]]
name = "noop"
kind = "sleep"
shards = 4
requires = ["test"]
[stages.params]
ms = 10
[[stages]]
name = "warm"
kind = "fail_n"
requires = ["test"]
[stages.params]
n = 0
[[stages]]
name = "flaky"
kind = "fail_n"
inputs = ["eval"]
requires = ["test"]
retries = 2
[stages.params]
n = 1
"#;

struct Prometheus(Child);

impl Drop for Prometheus {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn json(addr: &str, path: &str) -> serde_json::Value {
    let (status, body) = http_get(addr, path);
    assert!(status.contains("200"), "GET {path}: {status}\n{body}");
    serde_json::from_str(&body).unwrap_or_else(|e| panic!("GET {path}: {e}\n{body}"))
}

/// Metric names in Prometheus text (from `# TYPE` lines).
fn exported(text: &str, into: &mut BTreeSet<String>) {
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# TYPE ")
            && let Some(name) = rest.split_whitespace().next()
        {
            into.insert(name.to_string());
        }
    }
}

fn metric_names(expr: &str) -> Vec<String> {
    let mut out = Vec::new();
    let b = expr.as_bytes();
    let mut i = 0;
    while let Some(p) = expr[i..].find("g2a_") {
        let start = i + p;
        let mut end = start;
        while end < b.len() && (b[end].is_ascii_lowercase() || b[end] == b'_' || b[end].is_ascii_digit()) {
            end += 1;
        }
        let mut name = &expr[start..end];
        for suffix in ["_bucket", "_sum", "_count"] {
            if let Some(s) = name.strip_suffix(suffix) {
                name = s;
            }
        }
        out.push(name.to_string());
        i = end;
    }
    out
}

fn encode(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[test]
fn prometheus_scrapes_the_cluster_and_every_dashboard_query_is_served() {
    // Few log lines an attempt: the limit panel has a hit to show.
    let mut c = Cluster::with_coordinator_args("dash", &["--max-log-lines", "3"]);
    let coord = format!("127.0.0.1:{}", c.http_port);

    // A real Prometheus with the shipped scrape configuration, watching from the start.
    let tsdb = tempfile::tempdir().expect("tsdb");
    let shipped = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("dashboards/prometheus.yml"))
        .expect("dashboards/prometheus.yml");
    let config = shipped
        .replace("127.0.0.1:9464", &coord)
        .replace("cluster: g2a", &format!("cluster: {}", c.cluster))
        .replace("5s", "1s");
    let config_path = tsdb.path().join("prometheus.yml");
    std::fs::write(&config_path, config).expect("config");
    let port = free_port();
    let prom_addr = format!("127.0.0.1:{port}");
    let child = Command::new("prometheus")
        .arg(format!("--config.file={}", config_path.display()))
        .arg(format!("--storage.tsdb.path={}", tsdb.path().join("data").display()))
        .arg(format!("--web.listen-address={prom_addr}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the `prometheus` binary (Debian's prometheus package; scripts/setup.sh installs it)");
    let _prom = Prometheus(child);
    let t = Instant::now();
    while std::net::TcpStream::connect(&prom_addr).is_err() {
        assert!(t.elapsed() < Duration::from_secs(30), "prometheus did not start listening on {prom_addr}");
        std::thread::sleep(Duration::from_millis(200));
    }
    // It listens before its storage is open and answers 503 until then: wait for `/-/ready`.
    while !http_get(&prom_addr, "/-/ready").0.contains("200") {
        assert!(t.elapsed() < Duration::from_secs(30), "prometheus on {prom_addr} did not become ready");
        std::thread::sleep(Duration::from_millis(200));
    }
    // Scraped once before anything happens: every increase is seen from its start.
    while json(&prom_addr, "/api/v1/targets")["data"]["activeTargets"]
        .as_array()
        .is_none_or(|ts| !ts.iter().any(|t| t["labels"]["job"] == "g2a-coordinator" && t["health"] == "up"))
    {
        assert!(t.elapsed() < Duration::from_secs(30), "prometheus did not scrape the coordinator");
        std::thread::sleep(Duration::from_millis(200));
    }

    c.add_worker("sim", "sim,render,train");
    c.add_worker("tester", "test");
    c.submit(&(common::small_pipeline("metrics") + NOOP_STAGE));
    let counts = c.wait_done("metrics", 11, Duration::from_secs(300));
    assert_eq!(counts.get("completed").copied(), Some(11), "{counts:?}");
    let done = Instant::now();
    // A call with a wrong token, for the refusals panel.
    let o = c.g2a(&["cancel", "metrics", "--token", "wrong-token-456"]);
    assert!(!o.status.success(), "a cancel with a wrong token was taken");

    // Every metric name the coordinator and the workers export.
    let mut names = BTreeSet::new();
    exported(&http_get(&coord, "/metrics").1, &mut names);
    // A worker's metrics address comes with its announcement, which the coordinator asks
    // for when the worker appears and again after a back-off when it gets no answer: a
    // worker can have leased and finished tasks before its answer is in.
    let deadline = Instant::now() + Duration::from_secs(30);
    let sd = loop {
        let sd = json(&coord, "/sd");
        if sd.as_array().is_some_and(|g| g.len() >= 2) || Instant::now() > deadline {
            break sd;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let groups = sd.as_array().expect("sd list");
    assert_eq!(groups.len(), 2, "both workers are discoverable: {sd}");
    for g in groups {
        assert_eq!(g["labels"]["cluster"].as_str(), Some(c.cluster.as_str()), "{g}");
        for t in g["targets"].as_array().expect("targets") {
            exported(&http_get(t.as_str().expect("addr"), "/metrics").1, &mut names);
        }
    }

    // The coordinator and both discovered workers become healthy targets.
    let t = Instant::now();
    loop {
        let up = json(&prom_addr, "/api/v1/targets");
        let healthy = up["data"]["activeTargets"]
            .as_array()
            .map(|ts| ts.iter().filter(|t| t["health"] == "up").count())
            .unwrap_or(0);
        if healthy == 3 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "targets not up: {up}");
        std::thread::sleep(Duration::from_millis(500));
    }
    // Series exist: the live worker count, and a worker's slots labelled by worker and cluster.
    let t = Instant::now();
    loop {
        let v = json(&prom_addr, &format!("/api/v1/query?query={}", encode("g2a_workers_alive")));
        let alive = v["data"]["result"][0]["value"][1].as_str().map(str::to_string);
        let slots =
            json(&prom_addr, &format!("/api/v1/query?query={}", encode("g2a_worker_slots{job=\"g2a-worker\"}")));
        let labelled = slots["data"]["result"]
            .as_array()
            .map(|r| {
                r.iter().filter(|s| s["metric"]["worker"].is_string() && s["metric"]["cluster"].is_string()).count()
            })
            .unwrap_or(0);
        if alive.as_deref() == Some("2") && labelled == 2 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "series missing: alive {alive:?}, {slots}");
        std::thread::sleep(Duration::from_millis(500));
    }

    // Rates need two samples: every target is scraped twice more after the pipeline ended.
    let t = Instant::now();
    loop {
        let secs = done.elapsed().as_secs();
        let q = format!("min(count_over_time(up[{}s]))", secs.max(1));
        let v = json(&prom_addr, &format!("/api/v1/query?query={}", encode(&q)));
        let scrapes: f64 = v["data"]["result"][0]["value"][1].as_str().and_then(|n| n.parse().ok()).unwrap_or(0.0);
        if scrapes >= 2.0 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "targets not scraped twice since the pipeline ended: {v}");
        std::thread::sleep(Duration::from_millis(500));
    }
    // Every dashboard: imports as shipped, and every query is served.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("dashboards/grafana");
    let mut boards = 0;
    let mut empty = Vec::new();
    for entry in std::fs::read_dir(&dir).expect("dashboards/grafana") {
        let path = entry.expect("entry").path();
        let board: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("dashboard JSON");
        boards += 1;
        let vars: Vec<&str> = board["templating"]["list"]
            .as_array()
            .expect("variables")
            .iter()
            .filter_map(|v| v["name"].as_str())
            .collect();
        assert!(vars.contains(&"datasource") && vars.contains(&"cluster"), "{}: {vars:?}", path.display());
        let panels = board["panels"].as_array().expect("panels");
        let ids: BTreeSet<u64> = panels.iter().filter_map(|p| p["id"].as_u64()).collect();
        assert_eq!(ids.len(), panels.len(), "{}: panel ids are unique", path.display());
        let mut cells = BTreeSet::new();
        for p in panels {
            let g = &p["gridPos"];
            let (x, y, w, h) = (g["x"].as_u64(), g["y"].as_u64(), g["w"].as_u64(), g["h"].as_u64());
            let (x, y, w, h) = (x.expect("x"), y.expect("y"), w.expect("w"), h.expect("h"));
            assert!(x + w <= 24, "{}: panel {} is off the grid", path.display(), p["title"]);
            for cx in x..x + w {
                for cy in y..y + h {
                    assert!(cells.insert((cx, cy)), "{}: panel {} overlaps another", path.display(), p["title"]);
                }
            }
            assert_eq!(p["datasource"]["uid"], "${datasource}", "{}: {}", path.display(), p["title"]);
            let mut exprs: Vec<String> = p["targets"]
                .as_array()
                .expect("targets")
                .iter()
                .map(|t| t["expr"].as_str().expect("expr").to_string())
                .collect();
            if p == &panels[0] {
                // The board's annotations, once.
                exprs.extend(
                    board["annotations"]["list"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(|a| a["expr"].as_str().map(String::from)),
                );
            }
            for expr in exprs {
                assert!(expr.contains("$cluster"), "{}: `{expr}` ignores the cluster variable", path.display());
                for name in metric_names(&expr) {
                    assert!(names.contains(&name), "{}: `{expr}` uses {name}, which nothing exports", path.display());
                }
                let q = expr.replace("$cluster", ".*");
                let v = json(&prom_addr, &format!("/api/v1/query?query={}", encode(&q)));
                assert_eq!(v["status"], "success", "{}: Prometheus refused `{q}`: {v}", path.display());
                if v["data"]["result"].as_array().is_none_or(Vec::is_empty) {
                    empty.push(format!("{}: {} `{q}`", path.display(), p["title"]));
                }
            }
        }
    }
    assert!(boards >= 4, "the scheduler, workers, training and evaluation dashboards");
    assert!(empty.is_empty(), "queries that return no data for a pipeline Prometheus watched:\n{}", empty.join("\n"));
}
