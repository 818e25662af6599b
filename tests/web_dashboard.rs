//! The coordinator's web dashboard in a real browser: headless Chromium (Debian's
//! `chromium`, installed by `scripts/setup.sh`) loads the page from a live coordinator running
//! a small pipeline (a dataset, a training run, an evaluation), sees tasks waiting and then
//! completed, the training curve drawn and the success table filled, and saves a screenshot.
//! The page loads nothing from outside the coordinator.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

mod common;

use common::{Cluster, http_get};

/// A plain HTTP/1.0 GET returning the raw response bytes.
fn get_bytes(addr: &str, path: &str) -> Vec<u8> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").expect("write");
    let mut out = Vec::new();
    s.read_to_end(&mut out).expect("read");
    out
}

/// The page's DOM after its scripts ran for `budget_ms` of virtual time.
fn dump_dom(url: &str, profile: &Path, extra: &[&str]) -> String {
    let o = Command::new("chromium")
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        .args(["--disable-component-update", "--no-first-run", "--virtual-time-budget=4000"])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(url)
        .output()
        .expect("the `chromium` binary (Debian's chromium package; scripts/setup.sh installs it)");
    assert!(o.status.success(), "chromium failed: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn the_dashboard_shows_tasks_complete_curves_and_the_success_table_in_a_browser() {
    let mut c = Cluster::new("web");
    c.add_worker("sim", "sim,render,train");
    let base = format!("http://127.0.0.1:{}/", c.http_port);
    let profile = tempfile::tempdir().expect("profile");

    // The page and its assets come from the coordinator, and nothing else is referenced.
    let (status, html) = http_get(&format!("127.0.0.1:{}", c.http_port), "/");
    assert!(status.contains("200"), "{status}");
    let loads_external = |text: &str| {
        ["src=\"http", "href=\"http", "src=\"//", "href=\"//", "url(http", "fetch(\"http", "import \"http", "@import"]
            .iter()
            .any(|p| text.contains(p))
    };
    assert!(!loads_external(&html), "the page must not load external resources");
    for asset in ["/assets/app.js", "/assets/style.css"] {
        let (status, body) = http_get(&format!("127.0.0.1:{}", c.http_port), asset);
        assert!(status.contains("200") && !body.is_empty(), "{asset}: {status}");
        assert!(!loads_external(&body), "{asset} loads an external resource");
    }

    let t = Instant::now();
    while !http_get(&format!("127.0.0.1:{}", c.http_port), "/api/workers").1.contains("\"sim\"") {
        assert!(t.elapsed() < Duration::from_secs(30), "the worker did not join");
        std::thread::sleep(Duration::from_millis(200));
    }
    c.submit(&common::small_pipeline("web"));
    // Early on, the browser sees the pipeline with tasks that are not completed yet.
    let early = dump_dom(&base, profile.path(), &["--dump-dom"]);
    assert!(early.contains("web (revision 1)"), "the pipeline is listed:\n{early}");
    let pending = ["data-state=\"ready\"", "data-state=\"leased\"", "data-state=\"blocked\""];
    assert!(pending.iter().any(|s| early.contains(s)), "tasks waiting or running early on:\n{early}");
    assert!(early.contains("sim, render, train"), "the worker and its capabilities:\n{early}");

    let counts = c.wait_done("web", 5, Duration::from_secs(300));
    assert_eq!(counts.get("completed").copied(), Some(5), "{counts:?}");
    // Then every task completed, the training curve drawn and the success table filled.
    let t = Instant::now();
    let late = loop {
        let dom = dump_dom(&base, profile.path(), &["--dump-dom"]);
        if dom.contains("success-table") && dom.contains("polyline") && dom.contains("/api/image/") {
            break dom;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "the page did not fill in:\n{dom}");
        std::thread::sleep(Duration::from_millis(500));
    };
    assert_eq!(late.matches("data-state=\"completed\"").count(), 5, "{late}");
    assert_eq!(late.matches("<td class=\"ran\">0:").count(), 5, "each task's run time (h:mm:ss):\n{late}");
    assert!(!late.contains("data-state=\"leased\""), "{late}");
    assert!(late.contains("data-policy=\"gen2act\"") && (late.contains("0/1") || late.contains("1/1")), "{late}");
    assert!(late.contains("class=\"live ok\""), "the page reached the coordinator:\n{late}");
    // The page's Table 1 is the markdown report's, cell for cell: both come from the report
    // crate's one reading of the store.
    let md = c.g2a(&["report", "web"]);
    assert!(md.status.success(), "g2a report: {}", String::from_utf8_lossy(&md.stderr));
    let md = String::from_utf8_lossy(&md.stdout);
    let start = md.find("## Table 1: success by generalization level").expect("Table 1 in the report");
    let rows: Vec<Vec<&str>> = md[start..]
        .lines()
        .skip(4)
        .take_while(|l| l.starts_with("| "))
        .map(|l| l.trim_matches('|').split(" | ").map(str::trim).collect())
        .collect();
    assert!(!rows.is_empty(), "{md}");
    assert_eq!(late.matches("<tr data-policy=").count(), rows.len(), "a row a policy:\n{md}\n{late}");
    for cell in rows.iter().flat_map(|r| &r[1..]) {
        assert!(late.contains(&format!("<td>{cell}</td>")), "the page lacks the report's cell `{cell}`:\n{md}\n{late}");
    }
    // The episode preview: the generated video beside the rollout, an animated PNG served by
    // the coordinator.
    let at = late.find("/api/image/").expect("an episode preview on the page");
    let id: String = late[at + "/api/image/".len()..].chars().take_while(char::is_ascii_hexdigit).collect();
    assert_eq!(id.len(), 64, "{late}");
    let image = get_bytes(&format!("127.0.0.1:{}", c.http_port), &format!("/api/image/{id}"));
    let body = image.windows(4).position(|w| w == b"\r\n\r\n").map(|i| &image[i + 4..]).unwrap_or(&[]);
    assert!(image.starts_with(b"HTTP/1.1 200") || image.starts_with(b"HTTP/1.0 200"), "the preview is served");
    assert!(body.starts_with(b"\x89PNG") && body.windows(4).any(|w| w == b"acTL"), "an animated PNG");

    // A screenshot of the filled page (docs/dashboard.png is one of these).
    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    let _ = std::fs::remove_file(&shot);
    dump_dom(&base, profile.path(), &[&format!("--screenshot={}", shot.display()), "--window-size=1280,1700"]);
    let png = std::fs::read(&shot).expect("the screenshot was written");
    assert!(png.starts_with(b"\x89PNG") && png.len() > 20_000, "a real screenshot ({} bytes)", png.len());
}
