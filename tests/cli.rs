//! End-to-end tests of the `g2a` binary: real processes, real files.

use std::process::Command;

mod common;

fn g2a(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_g2a")).args(args).output().expect("run g2a")
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn sim_tasks_lists_the_suite_as_json() {
    let o = g2a(&["sim", "tasks", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let rows = rows.as_array().expect("array");
    assert!(rows.len() >= 12);
    assert!(rows.iter().any(|r| r["task"] == "open_door" && r["splits"][0] == "MTG"));
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    // `g2a ... | head` where the reader has gone: no panic, exit 0, for the tables and the JSON.
    for args in [&["sim", "tasks"][..], &["sim", "tasks", "--json"]] {
        let (reader, writer) = std::io::pipe().expect("pipe");
        drop(reader);
        let o = Command::new(env!("CARGO_BIN_EXE_g2a")).args(args).stdout(writer).output().expect("run g2a");
        assert!(o.status.success() && !stderr(&o).contains("panicked"), "{args:?}: {:?} {}", o.status, stderr(&o));
    }
}

#[test]
fn record_then_preview() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("eps");
    let o = g2a(&[
        "sim",
        "record",
        "--task",
        "push_block",
        "--level",
        "G",
        "--seeds",
        "3..5",
        "--size",
        "64",
        "--out",
        out.to_str().expect("utf8"),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(summary["tasks"][0]["episodes"], 2);
    assert_eq!(summary["tasks"][0]["successes"], 2);
    let mut files: Vec<_> = std::fs::read_dir(&out).expect("dir").map(|e| e.expect("entry").path()).collect();
    files.sort();
    assert_eq!(files.len(), 2);
    let png = dir.path().join("preview.png");
    let o = g2a(&["sim", "preview", files[0].to_str().expect("utf8"), "--out", png.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&png).expect("png");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.windows(4).any(|w| w == b"acTL"), "the preview is an animated PNG");
}

#[test]
fn bad_input_exits_non_zero_with_a_named_error_and_writes_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("none");
    let o_str = out.to_str().expect("utf8");
    let cases: [(&[&str], &str); 6] = [
        (&["sim", "record", "--task", "juggle", "--out", o_str], "juggle"),
        (&["sim", "record", "--task", "pick_block", "--level", "XG", "--out", o_str], "XG"),
        (&["sim", "record", "--task", "pick_block", "--seeds", "9..3", "--out", o_str], "9..3"),
        (&["sim", "record", "--task", "wipe_spill", "--level", "train", "--out", o_str], "wipe_spill"),
        // A malformed comparison is refused before the cluster starts (or is asked).
        (&["run", "examples/noop.toml", "--compare", "gen2act", "--out", o_str], "FIRST:SECOND"),
        (&["report", "p", "--compare", "gen2act:", "--out", o_str], "`--compare gen2act:`"),
    ];
    for (args, needle) in cases {
        let o = g2a(args);
        assert!(!o.status.success(), "{args:?} should fail");
        let e = stderr(&o);
        assert!(e.starts_with("error: ") && e.contains(needle), "{args:?}: {e}");
        assert!(!out.exists(), "{args:?} left output behind");
    }
    let bad_suite = dir.path().join("suite.toml");
    std::fs::write(&bad_suite, "name = 3").expect("write");
    let o = g2a(&["sim", "tasks", "--suite", bad_suite.to_str().expect("utf8")]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("suite.toml"), "{}", stderr(&o));
}

/// Processes whose command line contains `needle`, by pid.
fn processes_with(needle: &str) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    entries
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            String::from_utf8_lossy(&cmd).contains(needle)
        })
        .collect()
}

#[test]
fn the_worker_daemons_of_a_killed_run_stop_with_it() {
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("nap.toml");
    let spec = "name = \"nap\"\n[[stages]]\nname = \"nap\"\nkind = \"sleep\"\nrequires = [\"test\"]\n[stages.params]\nms = 120000\n";
    std::fs::write(&file, spec).expect("write");
    let out = dir.path().join("out");
    let mut run = Command::new(env!("CARGO_BIN_EXE_g2a"))
        .args(["run", file.to_str().expect("utf8"), "--workers", "2", "--out", out.to_str().expect("utf8")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("g2a run");
    // The workers' command lines name their data folders, inside this test's folder.
    let marker = out.join("worker-").to_string_lossy().into_owned();
    let deadline = Instant::now() + Duration::from_secs(60);
    let joined =
        |i: usize| std::fs::read_to_string(out.join(format!("worker-{i}.log"))).is_ok_and(|l| l.contains("joined"));
    while processes_with(&marker).len() < 2 || !(joined(0) && joined(1)) {
        assert!(Instant::now() < deadline, "g2a run did not start its two worker daemons");
        std::thread::sleep(Duration::from_millis(100));
    }
    // Both have joined (the nap task goes to one of them). Killed outright, with no chance
    // to stop them itself, `g2a run` leaves no worker behind.
    run.kill().expect("kill -9");
    run.wait().expect("reaped");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !processes_with(&marker).is_empty() {
        assert!(Instant::now() < deadline, "worker daemons outlived their run: {:?}", processes_with(&marker));
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn follow_runs_made_apart_merge_into_one_paired_comparison() {
    let dir = tempfile::tempdir().expect("tmp");
    let part = |seed: &str| {
        let o = g2a(&[
            "bench",
            "follow",
            "--variants",
            "rt1,rt1-gc",
            "--seeds",
            seed,
            "--steps",
            "80",
            "--demos",
            "16",
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let path = dir.path().join(format!("{seed}.json"));
        std::fs::write(&path, &o.stdout).expect("write");
        path.to_str().expect("utf8").to_string()
    };
    let (a, b) = (part("0"), part("1"));
    let o = g2a(&["bench", "follow", "--merge", &format!("{a},{b}"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let seeds: Vec<u64> =
        v["runs"].as_array().expect("runs").iter().map(|r| r["seed"].as_u64().expect("seed")).collect();
    assert_eq!(seeds, [0, 0, 1, 1]);
    assert_eq!(v["pairs"][0]["seeds"], 2, "{}", v["pairs"]);
    let free = v["input_free_loss"].as_f64().expect("input-free loss");
    assert!(free > 1.0, "{free}");
    let table = g2a(&["bench", "follow", "--merge", &format!("{a},{b}")]);
    assert!(String::from_utf8_lossy(&table.stdout).contains("McNemar"), "{}", stderr(&table));
    let cases: [(&[&str], &str); 3] = [
        (&["bench", "follow", "--merge", &format!("{a},{a}")], "again"),
        (&["bench", "follow", "--merge", "/nonexistent.json"], "/nonexistent.json"),
        (&["bench", "follow", "--set", "train.lrr=1"], "lrr"),
    ];
    for (args, needle) in cases {
        let o = g2a(args);
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(stderr(&o).starts_with("error: ") && stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn a_file_that_reuses_another_files_work_is_refused_on_a_store_without_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let stage = |from_cache: bool| {
        format!(
            "[[stages]]\nname = \"work\"\nkind = \"echo\"\nrequires = [\"test\"]\nfrom_cache = {from_cache}\n[stages.params]\nsalt = 1\n"
        )
    };
    let first = dir.path().join("first.toml");
    std::fs::write(&first, format!("name = \"first\"\n{}", stage(false))).expect("write");
    let reuse = dir.path().join("reuse.toml");
    let more = "[[stages]]\nname = \"more\"\nkind = \"echo\"\ninputs = [\"work\"]\nrequires = [\"test\"]\n";
    std::fs::write(&reuse, format!("name = \"reuse\"\n{}{more}", stage(true))).expect("write");
    let out = dir.path().join("out");
    let run = |file: &std::path::Path| {
        g2a(&["run", file.to_str().expect("utf8"), "--workers", "1", "--out", out.to_str().expect("utf8")])
    };
    let o = run(&reuse);
    assert!(!o.status.success(), "the store has none of `first`'s work");
    let e = stderr(&o);
    assert!(
        e.contains("error: the pipeline was not submitted: pipeline `reuse`: stage `work` is marked `from_cache`"),
        "{e}"
    );
    // Refused before any worker daemon started: none has a log or a data folder.
    assert!(!out.join("worker-0.log").exists() && !out.join("worker-0").exists(), "a refused run started workers");
    // The work made by the file it reuses, in the same store: served, and only `more` runs.
    let o = run(&first);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("pipeline `first` finished; it has no `eval` or `chain` stage, so no report"));
    let o = run(&reuse);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("pipeline reuse revision 1 submitted (1 tasks from the cache)"), "{}", stderr(&o));
}

#[test]
fn scene_exports_mjcf_that_loads_and_check_names_a_broken_file() {
    let dir = tempfile::tempdir().expect("tmp");
    let xml = dir.path().join("scene.xml");
    let o = g2a(&[
        "sim",
        "scene",
        "--task",
        "open_door",
        "--level",
        "MTG",
        "--seed",
        "4",
        "--out",
        xml.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = g2a(&["sim", "scene", "--check", xml.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("actuators"));
    let broken = dir.path().join("broken.xml");
    let text = std::fs::read_to_string(&xml).expect("read").replace("</worldbody>", "");
    std::fs::write(&broken, text).expect("write");
    let o = g2a(&["sim", "scene", "--check", broken.to_str().expect("utf8")]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("broken.xml"), "{}", stderr(&o));
    // The draw itself, as JSON: a trace task's point and where it is.
    let o = g2a(&["sim", "scene", "--task", "reach_any_height", "--level", "G", "--seed", "4", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let spec: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let path = spec["path"].as_array().expect("a path");
    let height = path[0][2].as_f64().expect("a height");
    assert!(path.len() == 1 && (0.07..=0.18).contains(&height), "{spec}");
    assert_eq!(spec["instruction"], "reach a point in the air");
}

#[test]
fn datagen_writes_a_manifest_and_refuses_bad_shares() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("ds");
    let o = g2a(&[
        "datagen",
        "--tasks",
        "press_button",
        "--split",
        "MTG",
        "--episodes",
        "2",
        "--size",
        "48",
        "--frames",
        "6",
        "--queries",
        "8",
        "--implausible",
        "1",
        "--out",
        out.to_str().expect("utf8"),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).expect("manifest")).expect("json");
    let pairs = m["pairs"].as_array().expect("pairs");
    assert_eq!(pairs.len(), 2);
    assert!(pairs.iter().all(|p| p["plausibility"] != "plausible"), "every video was to be implausible");
    let o = g2a(&["datagen", "--implausible", "1.5", "--out", out.to_str().expect("utf8")]);
    assert!(!o.status.success() && stderr(&o).contains("--implausible"));
    // A dataset folder without a manifest names the file, and says the io error once.
    let missing = dir.path().join("none");
    let o = g2a(&[
        "train",
        "--data",
        missing.to_str().expect("utf8"),
        "--out",
        dir.path().join("ck").to_str().expect("utf8"),
    ]);
    let err = stderr(&o);
    assert!(!o.status.success() && err.contains("none/manifest.json"), "{err}");
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
}

#[test]
fn shipped_pipeline_examples_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).expect("examples") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "toml") {
            protocol::PipelineSpec::load(&p).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 1);
}

#[test]
fn a_taken_http_port_is_named_with_the_fix_and_its_cause_said_once() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = taken.local_addr().expect("addr").to_string();
    let store = tempfile::tempdir().expect("store");
    let listen = format!("tcp/127.0.0.1:{}", common::free_port());
    let o = g2a(&[
        "coordinator",
        "--cluster",
        "taken",
        "--listen",
        &listen,
        "--token",
        common::TOKEN,
        "--http",
        &addr,
        "--store",
        store.path().to_str().expect("utf8"),
    ]);
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains(&format!("cannot listen for HTTP on {addr}")) && err.contains("--http"), "{err}");
    assert_eq!(err.matches("Address already in use").count(), 1, "{err}");
}

#[test]
fn the_python_generator_sketch_speaks_the_current_wire_version() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/diffusers_server.py");
    let text = std::fs::read_to_string(&path).expect("diffusers_server.py");
    let v = protocol::msg::WIRE_VERSION;
    assert!(
        text.contains(&format!("json.dumps({{\"v\": {v}, \"body\": body}})")),
        "{} encodes another version",
        path.display()
    );
    assert!((1..v).all(|old| !text.contains(&format!("\"v\":{old},"))), "its docstring names an old version");
}
