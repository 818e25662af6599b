//! The sled store keeps every acknowledged transition, across reopening and across kill -9.

use std::io::{BufRead, Write};

use coordinator::{Config, Event, Reply, Scheduler, SledStore, Store};
use protocol::msg::{LeaseReply, LeaseRequest, Outcome, Report};
use protocol::{ArtifactId, Capability, PipelineSpec};

fn spec(name: &str, shards: u32) -> PipelineSpec {
    PipelineSpec::parse(
        &format!(
            "name = \"{name}\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = {shards}\nrequires = [\"test\"]\n"
        ),
        "test",
    )
    .expect("spec")
}

/// Runs `n` lease+complete cycles through the scheduler and the store, printing the task
/// of each acknowledged completion.
fn work(store: &mut SledStore, s: &mut Scheduler, n: usize, out: &mut dyn Write) {
    for i in 0..n {
        let now = i as u64;
        let (r, ch) = s.handle(
            now,
            Event::LeaseRequest(LeaseRequest {
                worker: "w".into(),
                capabilities: vec![Capability::Test],
                slots: 1,
                token: Default::default(),
                ..Default::default()
            }),
        );
        store.commit(s.state(), &ch).expect("commit");
        let Reply::Lease(LeaseReply::Granted(l)) = r else { return };
        let l = &l[0];
        let outputs = vec![ArtifactId::of(l.task.to_string().as_bytes())];
        let (_, ch) = s.handle(
            now,
            Event::Report(Report {
                worker: "w".into(),
                task: l.task.clone(),
                attempt: l.attempt,
                secret: Default::default(),
                outcome: Outcome::Completed(outputs),
                log: Vec::new(),
            }),
        );
        store.commit(s.state(), &ch).expect("commit");
        // Acknowledged only after the commit returned.
        let _ = writeln!(out, "{}", l.task.shard);
        let _ = out.flush();
    }
}

#[test]
fn state_survives_reopening() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut s = Scheduler::new(Config::default());
    {
        let mut store = SledStore::open(dir.path()).expect("open");
        assert!(store.load().expect("load").is_none());
        let (_, ch) = s.handle(0, Event::Submit(spec("p", 20)));
        store.commit(s.state(), &ch).expect("commit");
        work(&mut store, &mut s, 7, &mut std::io::sink());
    }
    let store = SledStore::open(dir.path()).expect("reopen");
    let loaded = store.load().expect("load").expect("state");
    assert_eq!(&loaded, s.state());
}

#[test]
fn a_store_of_another_version_is_refused_by_name() {
    let dir = tempfile::tempdir().expect("tmp");
    {
        let db = sled::open(dir.path()).expect("sled");
        db.open_tree("meta").expect("meta").insert("version", b"99".as_slice()).expect("insert");
        db.flush().expect("flush");
    }
    let err = SledStore::open(dir.path()).expect_err("version").to_string();
    assert!(err.contains("meta/version") && err.contains("99"), "{err}");
}

/// The child side of the crash test: works until killed.
#[test]
#[ignore = "run by kill_9_loses_no_acknowledged_transition"]
fn crash_child() {
    let Ok(dir) = std::env::var("G2A_CRASH_DIR") else { return };
    let mut store = SledStore::open(std::path::Path::new(&dir)).expect("open");
    let mut s = Scheduler::new(Config::default());
    let (_, ch) = s.handle(0, Event::Submit(spec("p", 100_000)));
    store.commit(s.state(), &ch).expect("commit");
    println!("ready");
    work(&mut store, &mut s, usize::MAX, &mut std::io::stdout());
}

#[test]
fn kill_9_loses_no_acknowledged_transition() {
    for trial in 0..3u64 {
        let dir = tempfile::tempdir().expect("tmp");
        let mut child = std::process::Command::new(std::env::current_exe().expect("exe"))
            .args(["--ignored", "--exact", "crash_child", "--nocapture", "--test-threads", "1"])
            .env("G2A_CRASH_DIR", dir.path())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn");
        let stdout = child.stdout.take().expect("stdout");
        let mut lines = std::io::BufReader::new(stdout).lines();
        let mut acked = Vec::new();
        let target = 40 + 25 * trial as usize;
        for line in lines.by_ref() {
            let line = line.expect("line");
            if let Ok(shard) = line.trim().parse::<u32>() {
                acked.push(shard);
                if acked.len() >= target {
                    break;
                }
            }
        }
        assert_eq!(acked.len(), target, "trial {trial}: the child acknowledged {} writes, not {target}", acked.len());
        // SIGKILL mid-work, while it still writes: no chance to flush or close.
        assert!(child.try_wait().expect("child status").is_none(), "trial {trial}: the child ended before the kill");
        child.kill().expect("kill");
        let _ = child.wait();
        let store = SledStore::open(dir.path()).expect("reopen after kill -9");
        let state = store.load().expect("load").expect("state");
        for shard in &acked {
            let t = state.tasks.values().find(|t| t.id.shard == *shard).expect("task");
            assert!(
                matches!(t.state, coordinator::TaskState::Completed { .. }),
                "trial {trial}: acknowledged completion of shard {shard} lost: {:?}",
                t.state
            );
        }
        // And the restarted scheduler carries on from there.
        let mut s = Scheduler::restore(Config::default(), state, 1_000_000);
        let (r, _) = s.handle(
            1_000_000,
            Event::LeaseRequest(LeaseRequest {
                worker: "w2".into(),
                capabilities: vec![Capability::Test],
                slots: 1,
                token: Default::default(),
                ..Default::default()
            }),
        );
        assert!(matches!(r, Reply::Lease(LeaseReply::Granted(_))));
    }
}

#[test]
fn task_logs_and_lineage_are_durable() {
    let dir = tempfile::tempdir().expect("tmp");
    let spec = protocol::PipelineSpec::parse(
        "name = \"p\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nrequires = [\"test\"]\n",
        "t",
    )
    .expect("spec");
    let task;
    let out = ArtifactId::of(b"out");
    {
        let mut store = SledStore::open(dir.path()).expect("open");
        let mut s = Scheduler::new(Config::default());
        let (_, ch) = s.handle(0, Event::Submit(spec));
        store.commit(s.state(), &ch).expect("commit");
        let (r, ch) = s.handle(
            1,
            Event::LeaseRequest(LeaseRequest {
                worker: "w".into(),
                capabilities: vec![Capability::Test],
                slots: 1,
                token: Default::default(),
                ..Default::default()
            }),
        );
        store.commit(s.state(), &ch).expect("commit");
        let Reply::Lease(LeaseReply::Granted(l)) = r else { panic!("no lease") };
        let l = &l[0];
        task = l.task.clone();
        let (_, ch) = s.handle(
            2,
            Event::Report(Report {
                worker: "w".into(),
                task: l.task.clone(),
                attempt: l.attempt,
                secret: Default::default(),
                outcome: Outcome::Completed(vec![out.clone()]),
                log: vec!["hello from the executor".into()],
            }),
        );
        store.commit(s.state(), &ch).expect("commit");
    }
    let store = SledStore::open(dir.path()).expect("reopen");
    let events = store.events(&task).expect("events");
    let texts: Vec<&str> = events.iter().map(|e| e.text.as_str()).collect();
    assert_eq!(texts, vec!["leased by w", "hello from the executor", "completed: 1 artifacts"]);
    assert!(events.windows(2).all(|w| w[0].at_ms <= w[1].at_ms));
    let l = store.lineage(&out).expect("lineage").expect("registered");
    assert_eq!(l.task, task);
    assert_eq!(store.lineage(&ArtifactId::of(b"other")).expect("lookup"), None);
}
