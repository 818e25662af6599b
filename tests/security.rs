//! Only the cluster's own workers and clients can act. A worker or client without the
//! cluster token is refused; so is a peer that forges a heartbeat, upload or report for
//! another worker's lease, and a submission with absurd numbers. Each refusal is clear,
//! counted in `g2a_auth_refused_total{call}`, and changes nothing.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use protocol::msg::{
    self, Ack, BlobChunk, BlobGet, BlobPut, BlobPutReply, Control, ControlCall, ControlReply, Heartbeat, InlineOutput,
    LeaseReply, LeaseRequest, Outcome, Report, ReportCall, ReportItem, ReportReply, UploadGrant, keys,
};
use protocol::{ArtifactId, Capability, LeaseSecret, PipelineSpec, TaskId, Token};

mod common;

use common::{Cluster, TOKEN};

/// One task that holds its lease for a few seconds.
const HELD: &str =
    "name = \"held\"\n[[stages]]\nname = \"a\"\nkind = \"sleep\"\nrequires = [\"test\"]\n[stages.params]\nms = 4000\n";

const TWO: &str = "name = \"two\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = 2\nrequires = [\"test\"]\n";

/// The coordinator's `/metrics` page.
fn metrics(c: &Cluster) -> String {
    common::http_get(&format!("127.0.0.1:{}", c.http_port), "/metrics").1
}

/// The value of the coordinator's `g2a_auth_refused_total` for `call`.
fn refused(c: &Cluster, call: &str) -> f64 {
    let label = format!("call=\"{call}\"");
    common::metric(&metrics(c), "g2a_auth_refused_total{", &label)
        .unwrap_or_else(|| panic!("no g2a_auth_refused_total{{{label}}} in /metrics"))
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn status_json(c: &Cluster) -> serde_json::Value {
    c.status().expect("status")
}

/// The one task of pipeline `p`, as the status lists it.
fn only_task(c: &Cluster, p: &str) -> serde_json::Value {
    let s = status_json(c);
    let pipeline = s["pipelines"].as_array().expect("pipelines").iter().find(|x| x["name"] == p).cloned();
    pipeline.expect("the pipeline")["tasks"][0].clone()
}

#[test]
fn a_worker_without_the_clusters_token_gets_no_work() {
    let mut c = Cluster::new("sec-worker");
    let log = c.store.path().join("rogue.log");
    let file = std::fs::File::create(&log).expect("log");
    c.add_worker_logging("rogue", "test", 2, &["--token", "wrong-token-456"], Stdio::from(file));
    c.submit(TWO);
    std::thread::sleep(Duration::from_millis(2500));
    let s = status_json(&c);
    let tasks = s["pipelines"][0]["tasks"].as_array().expect("tasks").clone();
    assert!(tasks.iter().all(|t| t["state"] == "ready" && t["attempt"] == 0), "a task was leased: {s}");
    assert!(refused(&c, "lease") >= 1.0);
    let said = std::fs::read_to_string(&log).expect("rogue.log");
    assert!(said.contains("gives this worker no work") && said.contains("cluster token"), "{said}");
    assert!(!said.contains("wrong-token-456"), "the token was printed: {said}");

    // A worker started without any token does not join at all, and says why.
    let o = Command::new(env!("CARGO_BIN_EXE_g2a"))
        .args(["worker", "--cluster", &c.cluster, "--connect", &c.endpoint, "--caps", "test"])
        .env_remove("G2A_TOKEN")
        .output()
        .expect("g2a worker");
    assert!(!o.status.success() && stderr(&o).contains("needs the cluster's token"), "{}", stderr(&o));

    // The cluster's own worker runs the pipeline.
    c.add_worker("w", "test");
    assert_eq!(c.wait_done("two", 2, Duration::from_secs(30)).get("completed"), Some(&2));
}

#[test]
fn a_peer_cannot_heartbeat_upload_or_report_for_another_workers_lease() {
    let mut c = Cluster::new("sec-forge");
    c.add_worker_with("w", "test", 1);
    c.submit(HELD);
    let t = Instant::now();
    let task = loop {
        let t0 = only_task(&c, "held");
        if t0["state"] == "leased" {
            break t0;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "never leased: {t0}");
        std::thread::sleep(Duration::from_millis(50));
    };
    // Everything a peer needs but the secret is public: the task, the attempt, the worker.
    let id: TaskId = serde_json::from_value(task["task"].clone()).expect("task id");
    assert_eq!((task["worker"].as_str(), task["attempt"].as_u64()), (Some("w"), Some(1)));
    let peer = c.peer();
    let cl = c.cluster.clone();
    let guess = LeaseSecret::from_hash(&blake3::hash(b"a guess"));

    // A heartbeat for w's lease, to keep it alive forever or to plant a checkpoint.
    for secret in [LeaseSecret::default(), guess.clone()] {
        let hb = Heartbeat {
            worker: "w".into(),
            task: id.clone(),
            attempt: 1,
            secret,
            progress: 0.99,
            message: "forged progress".into(),
            checkpoint: None,
        };
        let reply = Cluster::ask(&peer, &keys::heartbeat(&cl), msg::encode(&hb)).expect("an answer");
        match msg::decode::<Ack>(&reply).expect("ack") {
            Ack::Refused(e) => assert!(e.contains("secret"), "{e}"),
            Ack::Ok => panic!("a forged heartbeat was accepted"),
        }
    }

    // A completion for w's lease, with the bytes of a forged output inline.
    let forged = b"forged output".to_vec();
    let forged_id = ArtifactId::of(&forged);
    let call = ReportCall {
        reports: vec![ReportItem {
            report: Report {
                worker: "w".into(),
                task: id.clone(),
                attempt: 1,
                secret: guess.clone(),
                outcome: Outcome::Completed(vec![forged_id.clone()]),
                log: vec!["forged log line".into()],
            },
            inline: vec![InlineOutput { id: forged_id.clone(), len: forged.len() as u64 }],
        }],
        next: Some(LeaseRequest {
            worker: "w".into(),
            capabilities: vec![Capability::Test],
            slots: 1,
            token: Token::default(),
            ..Default::default()
        }),
    };
    let reply = Cluster::ask(&peer, &keys::report(&cl), msg::encode_with_bytes(&call, &forged)).expect("an answer");
    let reply: ReportReply = msg::decode(&reply).expect("report reply");
    assert!(matches!(&reply.acks[..], [Ack::Refused(e)] if e.contains("secret")), "{reply:?}");
    assert_eq!(reply.next, None, "a refused report asks for nothing");

    // Uploads under w's lease with a guessed secret, and under a wrong token.
    let other = b"planted bytes".to_vec();
    let other_id = ArtifactId::of(&other);
    for grant in [
        UploadGrant::Lease { worker: "w".into(), task: id.clone(), attempt: 1, secret: guess.clone() },
        UploadGrant::Token(Token::new("wrong-token-456")),
    ] {
        let put = BlobPut { upload: "rogue".into(), id: other_id.clone(), offset: 0, total: other.len() as u64, grant };
        let reply = Cluster::ask(&peer, &keys::blob_put(&cl), msg::encode_with_bytes(&put, &other)).expect("answer");
        match msg::decode::<BlobPutReply>(&reply).expect("put reply") {
            BlobPutReply::Refused(e) => assert!(e.contains("secret") || e.contains("token"), "{e}"),
            other => panic!("a forged upload was taken: {other:?}"),
        }
    }

    // A lease request and a cancel with a wrong token.
    let req = LeaseRequest {
        worker: "rogue".into(),
        capabilities: vec![Capability::Test],
        slots: 1,
        token: Token::new("wrong-token-456"),
        ..Default::default()
    };
    let reply = Cluster::ask(&peer, &keys::lease(&cl), msg::encode(&req)).expect("an answer");
    assert!(matches!(msg::decode::<LeaseReply>(&reply), Ok(LeaseReply::Refused(_))), "{reply:?}");
    let cancel =
        ControlCall { token: Token::new("wrong-token-456"), call: Control::Cancel { pipeline: "held".into() } };
    let reply = Cluster::ask(&peer, &keys::control(&cl), msg::encode(&cancel)).expect("an answer");
    match msg::decode::<ControlReply>(&reply).expect("control reply") {
        ControlReply::Refused(m) => assert!(m.contains("wrong cluster token") && !m.contains("wrong-token-456"), "{m}"),
        other => panic!("a cancel with a wrong token was taken: {other:?}"),
    }

    // Nothing changed: w's own attempt completes, with its own output; nothing forged is stored.
    let counts = c.wait_done("held", 1, Duration::from_secs(30));
    assert_eq!(counts.get("completed"), Some(&1), "{counts:?}");
    let done = only_task(&c, "held");
    assert_eq!(done["attempt"], 1, "the lease was never lost: {done}");
    let outputs: Vec<ArtifactId> = serde_json::from_value(done["outputs"].clone()).expect("outputs");
    assert!(outputs.len() == 1 && outputs[0] != forged_id, "{done}");
    for id in [&forged_id, &other_id] {
        let get = BlobGet { id: id.clone(), offset: 0, len: 1024, token: Token::default() };
        let reply = Cluster::ask(&peer, &keys::blob_get(&cl), msg::encode(&get)).expect("an answer");
        let (chunk, _) = msg::decode_with_bytes::<BlobChunk>(&reply).expect("chunk");
        assert!(matches!(chunk, BlobChunk::Error(_)), "forged bytes {id} were stored: {chunk:?}");
    }
    let o = c.g2a(&["logs", &id.to_string()]);
    let log = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && !log.contains("forged"), "{log}");
    for (call, at_least) in [("heartbeat", 2.0), ("report", 1.0), ("upload", 2.0), ("lease", 1.0), ("control", 1.0)] {
        assert!(refused(&c, call) >= at_least, "{call}: {}", refused(&c, call));
    }
    let _ = zenoh::Wait::wait(peer.close());
}

#[test]
fn reads_need_the_token_where_the_coordinator_says_so() {
    let c = Cluster::with_coordinator_args("sec-reads", &["--reads", "token"]);
    let bare = |token: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_g2a"));
        cmd.args(["status", "--cluster", &c.cluster, "--connect", &c.endpoint, "--timeout", "3"]);
        cmd.env_remove("G2A_TOKEN");
        if let Some(t) = token {
            cmd.args(["--token", t]);
        }
        cmd.output().expect("g2a status")
    };
    let o = bare(None);
    assert!(!o.status.success() && stderr(&o).contains("no cluster token"), "{}", stderr(&o));
    let o = bare(Some("wrong-token-456"));
    assert!(!o.status.success() && stderr(&o).contains("wrong cluster token"), "{}", stderr(&o));
    assert!(bare(Some(TOKEN)).status.success());
    let peer = c.peer();
    let get = BlobGet { id: ArtifactId::of(b"x"), offset: 0, len: 16, token: Token::default() };
    let reply = Cluster::ask(&peer, &keys::blob_get(&c.cluster), msg::encode(&get)).expect("an answer");
    let (chunk, _) = msg::decode_with_bytes::<BlobChunk>(&reply).expect("chunk");
    assert!(matches!(&chunk, BlobChunk::Error(e) if e.contains("cluster token")), "{chunk:?}");
    assert!(refused(&c, "control") >= 2.0 && refused(&c, "download") >= 1.0);
    let _ = zenoh::Wait::wait(peer.close());
}

#[test]
fn a_submission_over_the_wire_meets_the_checks_the_cli_makes() {
    let c = Cluster::new("sec-spec");
    let peer = c.peer();
    let base = PipelineSpec::parse(TWO, "two.toml").expect("spec");
    let submit = |spec: PipelineSpec| {
        let call = ControlCall { token: Token::new(TOKEN), call: Control::Submit { spec } };
        let reply = Cluster::ask(&peer, &keys::control(&c.cluster), msg::encode(&call)).expect("an answer");
        msg::decode::<ControlReply>(&reply).expect("control reply")
    };
    let mut shards = base.clone();
    shards.stages[0].shards = u32::MAX;
    let mut heartbeat = base.clone();
    heartbeat.stages[0].heartbeat_timeout_ms = u64::MAX;
    let mut retries = base.clone();
    retries.stages[0].retries = u32::MAX;
    let mut params = base.clone();
    params.stages[0].params.insert("no_such_param".into(), toml::Value::Integer(1));
    let mut level = PipelineSpec::parse(
        "name = \"ev\"\n[[stages]]\nname = \"e\"\nkind = \"eval\"\nrequires = [\"sim\"]\n[stages.params]\nlevels = [\"MG\"]\n",
        "ev.toml",
    )
    .expect("an eval spec");
    let mut task = PipelineSpec::parse(
        "name = \"co\"\n[[stages]]\nname = \"c\"\nkind = \"collect\"\nrequires = [\"sim\"]\n[stages.params]\nsplit = \"train\"\ntasks = [\"push_block\"]\nepisodes = 1\n",
        "co.toml",
    )
    .expect("a collect spec");
    level.stages[0].params.insert("levels".into(), toml::Value::Array(vec![toml::Value::String("XX".into())]));
    // Only the checks that know the task suite find this one.
    task.stages[0].params.insert("tasks".into(), toml::Value::Array(vec![toml::Value::String("no_such_task".into())]));
    for (what, spec, says) in [
        ("shards", shards, "shards"),
        ("heartbeat", heartbeat, "heartbeat_timeout_ms"),
        ("retries", retries, "retries"),
        ("an unknown parameter", params, "no_such_param"),
        ("an unknown level", level, "XX"),
        ("a task the suite lacks", task, "no_such_task"),
    ] {
        let t = Instant::now();
        match submit(spec) {
            ControlReply::Refused(m) => assert!(m.contains(says), "{what}: {m}"),
            other => panic!("{what}: taken: {other:?}"),
        }
        assert!(t.elapsed() < Duration::from_secs(3), "{what}: the refusal took {:?}", t.elapsed());
    }
    let s = status_json(&c);
    assert_eq!(s["pipelines"].as_array().map(Vec::len), Some(0), "a refused submission left a pipeline: {s}");
    // The same spec with sane numbers is taken.
    assert!(matches!(submit(base), ControlReply::Ok(_)));
    let _ = zenoh::Wait::wait(peer.close());
}

#[test]
fn messages_and_uploads_over_the_coordinators_limits_are_refused_and_counted() {
    let c = Cluster::with_coordinator_args(
        "sec-limits",
        &["--max-artifact-mib", "1", "--max-pending-upload-mib", "2", "--max-message-mib", "2"],
    );
    let peer = c.peer();
    let put = |total: u64, tag: &str, len: usize| {
        let bytes = vec![7u8; len];
        let put = BlobPut {
            upload: tag.into(),
            id: ArtifactId::of(tag.as_bytes()),
            offset: 0,
            total,
            grant: UploadGrant::Token(Token::new(TOKEN)),
        };
        let reply =
            Cluster::ask(&peer, &keys::blob_put(&c.cluster), msg::encode_with_bytes(&put, &bytes)).expect("answer");
        msg::decode::<BlobPutReply>(&reply).expect("put reply")
    };
    let mib = 1u64 << 20;
    match put(2 * mib, "big", 1024) {
        BlobPutReply::Refused(e) => assert!(e.contains("--max-artifact-mib"), "{e}"),
        other => panic!("an artifact over the limit was taken: {other:?}"),
    }
    // Two partial uploads that hold almost 1 MiB each fit in the 2 MiB of pending bytes; a
    // third that would pass the bound is refused.
    let most = (mib - 1) as usize;
    assert_eq!(put(mib, "first", most), BlobPutReply::Need(mib - 1));
    assert_eq!(put(mib, "second", most), BlobPutReply::Need(mib - 1));
    match put(mib, "third", 1024) {
        BlobPutReply::Refused(e) => assert!(e.contains("--max-pending-upload-mib"), "{e}"),
        other => panic!("an upload past the pending bound was taken: {other:?}"),
    }
    // A message over the size bound gets no answer, and a cut one a clear refusal; the
    // coordinator serves on.
    let other = c.peer();
    let huge = vec![b'x'; 3 << 20];
    assert_eq!(Cluster::ask(&other, &keys::control(&c.cluster), huge), None, "an oversized message was answered");
    let _ = zenoh::Wait::wait(other.close());
    let cut = msg::encode(&ControlCall {
        token: Token::new(TOKEN),
        call: Control::Status { pipeline: None, counts_only: false },
    });
    let reply = Cluster::ask(&peer, &keys::control(&c.cluster), cut[..cut.len() / 2].to_vec()).expect("answer");
    assert!(matches!(msg::decode::<ControlReply>(&reply), Ok(ControlReply::Refused(m)) if m.contains("malformed")));
    assert!(c.status().is_some(), "the coordinator stopped answering");
    // A report call over the reports one call may carry is refused whole, every report
    // named, before any is judged.
    let many = msg::MAX_LEASES_PER_REQUEST as usize + 1;
    let report = |shard| ReportItem {
        report: Report {
            worker: "w".into(),
            task: protocol::TaskId { pipeline: "p".into(), revision: 1, stage: "a".into(), shard },
            attempt: 1,
            secret: LeaseSecret::default(),
            outcome: Outcome::Completed(Vec::new()),
            log: Vec::new(),
        },
        inline: Vec::new(),
    };
    let call = ReportCall { reports: (0..many as u32).map(report).collect(), next: None };
    let reply = Cluster::ask(&peer, &keys::report(&c.cluster), msg::encode_with_bytes(&call, &[])).expect("answer");
    let reply: ReportReply = msg::decode(&reply).expect("report reply");
    assert_eq!(reply.acks.len(), many, "{reply:?}");
    assert!(
        reply.acks.iter().all(|a| matches!(a, Ack::Refused(e) if e.contains(&format!("{many} reports")))),
        "{:?}",
        reply.acks[0]
    );
    let metrics = metrics(&c);
    for limit in ["artifact_bytes", "pending_upload_bytes", "reports_per_call"] {
        let hits: Vec<&str> = metrics
            .lines()
            .filter(|l| l.starts_with("g2a_limit_hits_total{") && l.contains(&format!("limit=\"{limit}\"")))
            .collect();
        assert!(hits.len() == 1 && hits[0].ends_with(" 1"), "{limit}: {hits:?}");
    }
    let _ = zenoh::Wait::wait(peer.close());
}

#[test]
fn a_rogue_queryable_on_the_coordinators_keys_receives_no_call() {
    let c = Cluster::new("sec-rogue-queryable");
    let rogue = c.peer();
    let heard = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let q = zenoh::Wait::wait(rogue.declare_queryable(keys::control(&c.cluster)).complete(true)).expect("declare");
    let counter = heard.clone();
    std::thread::spawn(move || {
        while let Ok(query) = q.recv() {
            counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let forged = msg::encode(&ControlReply::Ok("pipeline taken over".into()));
            let _ = zenoh::Wait::wait(query.reply(query.key_expr().clone(), forged));
        }
    });
    std::thread::sleep(Duration::from_millis(500));
    // Clients' calls, the token of a submission included, reach the coordinator alone.
    for _ in 0..5 {
        let s = c.status().expect("the coordinator answers");
        assert!(s["pipelines"].is_array(), "{s}");
    }
    let out = c.submit(TWO);
    assert!(out.contains("submitted") && !out.contains("taken over"), "{out}");
    assert_eq!(heard.load(std::sync::atomic::Ordering::Relaxed), 0, "the rogue queryable received calls");
    let _ = zenoh::Wait::wait(rogue.close());
}
