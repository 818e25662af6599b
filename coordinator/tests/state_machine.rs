//! The scheduler's promises under scripted and random interleavings.

use coordinator::{Config, Event, Reply, Scheduler, State, TaskState};
use proptest::prelude::*;
use protocol::msg::{Ack, FailureKind, Heartbeat, LeaseReply, LeaseRequest, Outcome, Report};
use protocol::{ArtifactId, Capability, PipelineSpec, TaskId};

fn spec(name: &str, shards: u32, retries: u32) -> PipelineSpec {
    PipelineSpec::parse(
        &format!(
            r#"
name = "{name}"
[[stages]]
name = "a"
kind = "echo"
shards = {shards}
retries = {retries}
heartbeat_timeout_ms = 1000
requires = ["test"]
[[stages]]
name = "b"
kind = "echo"
inputs = ["a"]
retries = {retries}
heartbeat_timeout_ms = 1000
"#
        ),
        "test",
    )
    .expect("spec")
}

fn leasing(worker: &str) -> LeaseRequest {
    LeaseRequest {
        worker: worker.into(),
        capabilities: vec![Capability::Test],
        slots: 1,
        token: Default::default(),
        ..Default::default()
    }
}

fn req(worker: &str) -> Event {
    Event::LeaseRequest(leasing(worker))
}

fn grant(s: &mut Scheduler, now: u64, worker: &str) -> Option<protocol::msg::Lease> {
    match s.handle(now, req(worker)).0 {
        Reply::Lease(LeaseReply::Granted(l)) => l.into_iter().next(),
        _ => None,
    }
}

fn report(worker: &str, task: &TaskId, attempt: u32, outcome: Outcome) -> Event {
    Event::Report(Report {
        worker: worker.into(),
        task: task.clone(),
        attempt,
        secret: Default::default(),
        outcome,
        log: Vec::new(),
    })
}

fn done(task: &TaskId) -> Outcome {
    Outcome::Completed(vec![ArtifactId::of(task.to_string().as_bytes())])
}

/// Runs everything to the end with one healthy worker.
fn drain(s: &mut Scheduler, mut now: u64) -> u64 {
    s.handle(now, Event::WorkerJoined { worker: "finisher".into(), capabilities: vec![Capability::Test], slots: 4 });
    for _ in 0..10_000 {
        now += 50;
        s.handle(now, Event::Tick);
        match grant(s, now, "finisher") {
            Some(l) => {
                let (r, _) = s.handle(now, report("finisher", &l.task, l.attempt, done(&l.task)));
                assert_eq!(r, Reply::Ack(Ack::Ok));
            }
            None => {
                let pending = s.state().tasks.values().any(|t| !t.state.is_terminal());
                if !pending {
                    return now;
                }
                now += 1000;
            }
        }
    }
    panic!(
        "the pipeline never finished: {:#?}",
        s.state().tasks.values().filter(|t| !t.state.is_terminal()).collect::<Vec<_>>()
    );
}

#[test]
fn a_stage_starts_when_its_inputs_complete_and_gets_their_outputs() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 2, 0)));
    let l1 = grant(&mut s, 1, "w").expect("a/0");
    let l2 = grant(&mut s, 1, "w").expect("a/1");
    assert!(grant(&mut s, 1, "w").is_none(), "b must wait for a");
    let hb = Heartbeat {
        worker: "w".into(),
        task: l1.task.clone(),
        attempt: l1.attempt,
        secret: Default::default(),
        progress: 0.5,
        message: String::new(),
        checkpoint: None,
    };
    assert_eq!(s.handle(1, Event::Heartbeat(hb)).0, Reply::Ack(Ack::Ok));
    assert_eq!(s.progress(&l1.task), Some(0.5));
    s.handle(2, report("w", &l1.task, l1.attempt, done(&l1.task)));
    assert_eq!(s.progress(&l1.task), None, "progress is shown only while leased");
    s.handle(2, report("w", &l2.task, l2.attempt, done(&l2.task)));
    let b = grant(&mut s, 3, "w").expect("b");
    assert_eq!(b.task.stage, "b");
    assert_eq!(b.inputs.len(), 2);
}

#[test]
fn stale_and_foreign_reports_are_refused_and_change_nothing() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 1, 3)));
    let l = grant(&mut s, 0, "w1").expect("lease");
    // The lease expires; the task is leased again to another worker.
    s.handle(5_000, Event::Tick);
    let l2 = loop {
        if let Some(l2) = grant(&mut s, 60_000, "w2") {
            break l2;
        }
    };
    assert_eq!(l2.attempt, l.attempt + 1);
    let before = s.state().clone();
    let (r, ch) = s.handle(60_001, report("w1", &l.task, l.attempt, done(&l.task)));
    assert!(matches!(r, Reply::Ack(Ack::Refused(ref m)) if m.contains("stale attempt")), "{r:?}");
    assert_eq!(ch.stale, 1);
    let (r, _) = s.handle(60_001, report("w3", &l2.task, l2.attempt, done(&l2.task)));
    assert!(matches!(r, Reply::Ack(Ack::Refused(_))));
    let hb = Heartbeat {
        worker: "w1".into(),
        task: l.task.clone(),
        attempt: l.attempt,
        secret: Default::default(),
        progress: 0.5,
        message: String::new(),
        checkpoint: None,
    };
    assert!(matches!(s.handle(60_001, Event::Heartbeat(hb)).0, Reply::Ack(Ack::Refused(_))));
    assert_eq!(s.state(), &before);
    assert_eq!(s.handle(60_002, report("w2", &l2.task, l2.attempt, done(&l2.task))).0, Reply::Ack(Ack::Ok));
    // A duplicate of an accepted completion is acknowledged as the first was, and no effect
    // is recorded twice.
    let before = s.state().clone();
    let (r, ch) = s.handle(60_003, report("w2", &l2.task, l2.attempt, done(&l2.task)));
    assert_eq!(r, Reply::Ack(Ack::Ok));
    assert!(ch.is_empty(), "{ch:?}");
    assert_eq!(s.state(), &before);
}

#[test]
fn a_lost_worker_requeues_with_backoff_until_the_retry_limit_then_fails_dependents() {
    let mut s = Scheduler::new(Config { backoff_base_ms: 100, backoff_cap_ms: 1000, ..Config::default() });
    s.handle(0, Event::Submit(spec("p", 1, 2)));
    let mut now = 0;
    let mut attempts = Vec::new();
    loop {
        now += 2000;
        let Some(l) = grant(&mut s, now, "w") else { break };
        attempts.push(l.attempt);
        s.handle(now, Event::WorkerLost { worker: "w".into() });
    }
    assert_eq!(attempts, vec![1, 2, 3], "one try plus two retries");
    let a = s.state().tasks.values().find(|t| t.id.stage == "a").expect("a");
    assert!(matches!(&a.state, TaskState::Failed { error } if error.contains("worker w was lost")), "{:?}", a.state);
    let b = s.state().tasks.values().find(|t| t.id.stage == "b").expect("b");
    assert!(
        matches!(&b.state, TaskState::Failed { error } if error.contains("input stage `a` failed")),
        "{:?}",
        b.state
    );
    // retry-failed brings them back, and is idempotent once they run.
    assert_eq!(s.handle(now, Event::RetryFailed("p".into())).0, Reply::Done(2));
    drain(&mut s, now);
    assert!(s.state().tasks.values().all(|t| matches!(t.state, TaskState::Completed { .. })));
    assert_eq!(s.handle(now, Event::RetryFailed("p".into())).0, Reply::Done(0));
}

#[test]
fn a_task_lost_with_its_worker_is_runnable_at_once_and_backs_off_when_lost_again() {
    // A backoff long enough that any wait for it shows.
    let mut s = Scheduler::new(Config { backoff_base_ms: 10_000, backoff_cap_ms: 60_000, ..Config::default() });
    s.handle(0, Event::Submit(spec("p", 1, 3)));
    let first = grant(&mut s, 0, "w").expect("a lease");
    s.handle(5, Event::WorkerLost { worker: "w".into() });
    // Another worker gets it in the same millisecond: the loss says nothing against the task.
    let again = grant(&mut s, 5, "v").expect("the task at once, on another worker");
    assert_eq!((again.task.clone(), again.attempt), (first.task.clone(), 2));
    // Lost a second time, it waits as after any failure (a task that takes its workers
    // down keeps backing off).
    let waits: Vec<u64> = (0..64u64)
        .map(|seed| {
            let mut t = Scheduler::new(Config { backoff_base_ms: 10_000, backoff_cap_ms: 60_000, ..Config::default() });
            t.handle(0, Event::Submit(spec(&format!("p{seed}"), 1, 3)));
            grant(&mut t, 0, "w").expect("a lease");
            t.handle(1, Event::WorkerLost { worker: "w".into() });
            grant(&mut t, 1, "v").expect("the first retry");
            t.handle(2, Event::WorkerLost { worker: "v".into() });
            let rec = t.state().tasks.values().find(|r| r.id.stage == "a").expect("a");
            match rec.state {
                TaskState::Ready { not_before_ms } => not_before_ms - 2,
                ref other => panic!("{other:?}"),
            }
        })
        .collect();
    assert!(waits.iter().any(|w| *w > 0), "the second retry never backed off: {waits:?}");
    assert!(waits.iter().all(|w| *w <= 20_000), "beyond the second retry's bound: {waits:?}");
}

#[test]
fn a_bad_input_failure_is_not_retried_and_every_other_kind_is() {
    use FailureKind::*;
    for (kind, retried) in [(BadInput, false), (Worker, true), (Transport, true), (Storage, true), (Executor, true)] {
        let mut s = Scheduler::new(Config { backoff_base_ms: 0, backoff_cap_ms: 0, ..Config::default() });
        s.handle(0, Event::Submit(spec("p", 1, 3)));
        let first = grant(&mut s, 1_000, "w").expect("a");
        let (_, ch) = s.handle(1_500, report("w", &first.task, first.attempt, Outcome::failed(kind, "wrong")));
        let t = &s.state().tasks[&first.task];
        match (&t.state, retried) {
            (TaskState::Ready { .. }, true) => assert_eq!(t.retries_used, 1, "{kind:?}"),
            (TaskState::Failed { error }, false) => {
                assert_eq!(t.retries_used, 0, "{kind:?}: no retry spent");
                assert!(error.contains("wrong"), "{error}");
            }
            (state, _) => panic!("{kind:?}: a failure with 3 retries left went to {state:?}"),
        }
        let text: Vec<&str> = ch.events.iter().map(|(_, e)| e.text.as_str()).collect();
        let text = text.join("\n");
        let said = if retried { "retry in" } else { "not retried (bad input" };
        assert!(text.contains(said), "{kind:?}: `{said}` missing from {text}");
    }
}

#[test]
fn a_task_keeps_when_its_last_attempt_was_leased_and_when_it_ended() {
    let mut s = Scheduler::new(Config { backoff_base_ms: 100, backoff_cap_ms: 1000, ..Config::default() });
    s.handle(0, Event::Submit(spec("p", 1, 1)));
    let times = |s: &Scheduler, stage: &str| {
        let t = s.state().tasks.values().find(|t| t.id.stage == stage && t.id.revision == 1).expect("task");
        (t.started_ms, t.finished_ms)
    };
    assert_eq!(times(&s, "a"), (None, None), "never leased");
    let first = grant(&mut s, 1_000, "w").expect("a");
    assert_eq!(times(&s, "a"), (Some(1_000), None));
    s.handle(1_500, report("w", &first.task, first.attempt, Outcome::failed(FailureKind::Executor, "boom")));
    assert_eq!(times(&s, "a"), (Some(1_000), None), "a retry is not an end");
    let second = grant(&mut s, 5_000, "w").expect("a again");
    assert_eq!(times(&s, "a"), (Some(5_000), None), "the start is the attempt that holds it");
    s.handle(7_250, report("w", &second.task, second.attempt, done(&second.task)));
    assert_eq!(times(&s, "a"), (Some(5_000), Some(7_250)));
    let b = grant(&mut s, 8_000, "w").expect("b");
    s.handle(9_000, report("w", &b.task, b.attempt, done(&b.task)));
    // A new revision serves `a` from the cache (ended, never leased) and cancels nothing
    // that ran; a changed `b` that is cancelled before it runs ends without a start.
    let mut changed = spec("p", 1, 1);
    changed.stages[1].params.insert("steps".into(), toml::Value::Integer(5));
    s.handle(10_000, Event::Submit(changed));
    let rev2 = |s: &Scheduler, stage: &str| {
        let t = s.state().tasks.values().find(|t| t.id.stage == stage && t.id.revision == 2).expect("task");
        (t.started_ms, t.finished_ms)
    };
    assert_eq!(rev2(&s, "a"), (None, Some(10_000)), "from the cache");
    assert_eq!(rev2(&s, "b"), (None, None));
    s.handle(11_000, Event::Cancel("p".into()));
    assert_eq!(rev2(&s, "b"), (None, Some(11_000)), "cancelled while waiting");
}

#[test]
fn resubmission_is_idempotent_and_served_from_the_cache() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 3, 0)));
    let now = drain(&mut s, 0);
    let (r, ch) = s.handle(now, Event::Submit(spec("p", 3, 0)));
    assert!(matches!(r, Reply::Submitted { unchanged: true, .. }));
    assert!(ch.is_empty());
    // A changed stage b: stage a (3 tasks) comes from the cache, b reruns.
    let mut changed = spec("p", 3, 0);
    changed.stages[1].params.insert("steps".into(), toml::Value::Integer(5));
    let (r, _) = s.handle(now, Event::Submit(changed));
    assert!(matches!(r, Reply::Submitted { revision: 2, cached: 3, .. }), "{r:?}");
    let l = grant(&mut s, now + 1, "w").expect("b reruns");
    assert_eq!(l.task.stage, "b");
    assert!(grant(&mut s, now + 1, "w").is_none());
}

#[test]
fn a_from_cache_stage_whose_work_is_not_in_the_store_is_refused_before_anything_changes() {
    let mut s = Scheduler::new(Config::default());
    // Another file reuses `p`'s stages a and b and adds c; on an empty store it is refused.
    let reuse = |params: Option<i64>| {
        let mut r = spec("reuse", 3, 0);
        for st in &mut r.stages {
            st.from_cache = true;
        }
        if let Some(v) = params {
            r.stages[1].params.insert("steps".into(), toml::Value::Integer(v));
        }
        let mut c = r.stages[1].clone();
        (c.name, c.inputs, c.from_cache) = ("c".into(), vec!["b".into()], false);
        r.stages.push(c);
        r
    };
    let (r, ch) = s.handle(0, Event::Submit(reuse(None)));
    let Reply::Refused(e) = r else { panic!("{r:?}") };
    assert!(e.contains("stages `a`, `b` are marked `from_cache`"), "{e}");
    assert!(e.contains("whose store holds the work this file reuses"), "{e}");
    assert!(ch.is_empty() && s.state().tasks.is_empty(), "a refused submission changes nothing");
    // Once `p` has run, its work is served: c alone runs.
    s.handle(0, Event::Submit(spec("p", 3, 0)));
    let now = drain(&mut s, 0);
    let (r, _) = s.handle(now, Event::Submit(reuse(None)));
    assert!(matches!(r, Reply::Submitted { revision: 1, cached: 4, .. }), "{r:?}");
    let l = grant(&mut s, now + 1, "w").expect("c runs");
    assert_eq!(l.task.stage, "c");
    // A from-cache stage that differs from what ran (b with other parameters) is refused,
    // and the accepted revision goes on.
    let (r, ch) = s.handle(now + 2, Event::Submit(reuse(Some(5))));
    let Reply::Refused(e) = r else { panic!("{r:?}") };
    assert!(e.contains("stage `b` is marked `from_cache`, but its work"), "{e}");
    assert!(ch.is_empty());
    assert_eq!(s.state().pipelines["reuse"].revision, 1);
    // The flag is not part of a task's key: `p` with it is unchanged work.
    let mut p = spec("p", 3, 0);
    p.stages[0].from_cache = true;
    let (r, _) = s.handle(now + 3, Event::Submit(p));
    assert!(matches!(r, Reply::Submitted { revision: 2, cached: 4, .. }), "{r:?}");
}

#[test]
fn a_from_cache_stage_with_two_inputs_is_served_whatever_the_order_of_its_inputs() {
    let text = |name: &str, join_inputs: &str, join_from_cache: bool, more: &str| {
        format!(
            r#"
name = "{name}"
[[stages]]
name = "a"
kind = "echo"
shards = 2
requires = ["test"]
from_cache = {join_from_cache}
[[stages]]
name = "b"
kind = "echo"
inputs = ["a"]
from_cache = {join_from_cache}
[[stages]]
name = "j"
kind = "echo"
inputs = {join_inputs}
from_cache = {join_from_cache}
[stages.params]
salt = 1
{more}"#
        )
    };
    let parse = |t: String| PipelineSpec::parse(&t, "test").expect("spec");
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(parse(text("p", r#"["a", "b"]"#, false, ""))));
    let now = drain(&mut s, 0);
    let more = "[[stages]]\nname = \"k\"\nkind = \"echo\"\ninputs = [\"j\"]\n";
    // The join's inputs in the other order: the same key, so served; k alone runs.
    let (r, _) = s.handle(now, Event::Submit(parse(text("reuse", r#"["b", "a"]"#, true, more))));
    assert!(matches!(r, Reply::Submitted { revision: 1, cached: 4, .. }), "{r:?}");
    let l = grant(&mut s, now + 1, "w").expect("k runs");
    assert_eq!(l.task.stage, "k");
    // A join on one input only is other work (the same spec as `b` but for its parameter):
    // refused, naming it.
    let (r, ch) = s.handle(now + 2, Event::Submit(parse(text("other", r#"["a"]"#, true, more))));
    let Reply::Refused(e) = r else { panic!("{r:?}") };
    assert!(e.contains("stage `j` is marked `from_cache`"), "{e}");
    assert!(ch.is_empty() && !s.state().pipelines.contains_key("other"));
}

#[test]
fn the_same_spec_with_a_changed_executor_is_a_new_revision_that_reruns_that_kind() {
    // A record from before revisions kept their executors, of a spec with an `eval` stage
    // (a kind past version 1) after an `echo` stage (version 1).
    let text = r#"
name = "p"
[[stages]]
name = "a"
kind = "echo"
shards = 2
requires = ["test"]
[[stages]]
name = "e"
kind = "eval"
inputs = ["a"]
requires = ["test"]
"#;
    let p = PipelineSpec::parse(text, "test").expect("spec");
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(p.clone()));
    let now = drain(&mut s, 0);
    let (r, _) = s.handle(now, Event::Submit(p.clone()));
    assert!(matches!(r, Reply::Submitted { unchanged: true, revision: 1, .. }), "{r:?}");
    let mut old = s.state().clone();
    for rec in old.pipelines.values_mut() {
        rec.executors.clear();
    }
    // What an eval task's key was before `eval` had a version.
    let legacy = format!("{}/eval", Config::default().code_version);
    assert_ne!(protocol::spec::executor_version(&Config::default().code_version, "eval"), legacy);
    for t in old.tasks.values_mut().filter(|t| t.id.stage == "e") {
        let key = t.key.replace(protocol::TaskKey::new("old eval", 0, 1, &[], &legacy)).expect("keyed");
        let outputs = old.cache.remove(&key).expect("cached under the current key");
        old.cache.insert(t.key.clone().expect("keyed"), outputs);
    }
    let mut s = Scheduler::restore(Config::default(), old, now);
    let (r, _) = s.handle(now, Event::Submit(p.clone()));
    assert!(matches!(r, Reply::Submitted { unchanged: false, revision: 2, cached: 2, .. }), "echo cached: {r:?}");
    let l = grant(&mut s, now + 1, "w").expect("the eval task reruns");
    assert_eq!(l.task.stage, "e");
    drain(&mut s, now + 1);
    let (r, _) = s.handle(now + 2, Event::Submit(p.clone()));
    assert!(matches!(r, Reply::Submitted { unchanged: true, revision: 2, .. }), "{r:?}");
    // Another code version reruns every stage.
    let mut s =
        Scheduler::restore(Config { code_version: "9.9.9".into(), ..Config::default() }, s.state().clone(), now);
    let (r, _) = s.handle(now + 3, Event::Submit(p));
    assert!(matches!(r, Reply::Submitted { revision: 3, cached: 0, .. }), "{r:?}");
}

#[test]
fn cancel_is_idempotent_and_unknown_pipelines_are_refused() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 2, 0)));
    let l = grant(&mut s, 0, "w").expect("lease");
    assert_eq!(s.handle(1, Event::Cancel("p".into())).0, Reply::Done(3));
    assert_eq!(s.handle(2, Event::Cancel("p".into())).0, Reply::Done(0));
    assert!(matches!(s.handle(2, report("w", &l.task, l.attempt, done(&l.task))).0, Reply::Ack(Ack::Refused(_))));
    assert!(matches!(s.handle(2, Event::Cancel("q".into())).0, Reply::Refused(_)));
    assert!(grant(&mut s, 3, "w").is_none());
}

#[test]
fn pipelines_share_the_fleet_by_priority_and_capabilities_gate_tasks() {
    let mut s = Scheduler::new(Config::default());
    let mut hi = spec("hi", 30, 0);
    hi.priority = 3;
    s.handle(0, Event::Submit(hi));
    s.handle(0, Event::Submit(spec("lo", 30, 0)));
    let mut counts = std::collections::BTreeMap::new();
    for _ in 0..20 {
        let l = grant(&mut s, 1, "w").expect("lease");
        *counts.entry(l.task.pipeline.clone()).or_insert(0) += 1;
        s.handle(1, report("w", &l.task, l.attempt, done(&l.task)));
    }
    assert_eq!((counts["hi"], counts["lo"]), (15, 5), "{counts:?}");
    // A worker without the `test` capability gets nothing, and the status says why.
    let r = s
        .handle(
            2,
            Event::LeaseRequest(LeaseRequest {
                worker: "gpu".into(),
                capabilities: vec![Capability::Gpu],
                slots: 1,
                token: Default::default(),
                ..Default::default()
            }),
        )
        .0;
    assert_eq!(r, Reply::Lease(LeaseReply::NoWork));
    let mut t = Scheduler::new(Config::default());
    t.handle(0, Event::Submit(spec("p", 1, 0)));
    t.handle(0, Event::WorkerJoined { worker: "gpu".into(), capabilities: vec![Capability::Gpu], slots: 1 });
    assert!(t.waiting_reasons("p").iter().any(|r| r.contains("no live worker")), "{:?}", t.waiting_reasons("p"));
}

#[derive(Debug, Clone)]
enum Op {
    Join(u8),
    Lose(u8),
    Lease(u8, u32),
    Complete(usize),
    Fail(usize),
    Heartbeat(usize),
    Stale(usize),
    Tick(u16),
    Restart,
    Resubmit(u8),
    RetryFailed,
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        2 => (0u8..3).prop_map(Op::Join),
        2 => (0u8..3).prop_map(Op::Lose),
        4 => (0u8..3, 1u32..4).prop_map(|(i, n)| Op::Lease(i, n)),
        4 => any::<usize>().prop_map(Op::Complete),
        2 => any::<usize>().prop_map(Op::Fail),
        2 => any::<usize>().prop_map(Op::Heartbeat),
        2 => any::<usize>().prop_map(Op::Stale),
        2 => (0u16..3000).prop_map(Op::Tick),
        1 => Just(Op::Restart),
        1 => (0u8..2).prop_map(Op::Resubmit),
        1 => Just(Op::RetryFailed),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, .. ProptestConfig::default() })]

    /// Under any interleaving: attempts only grow, no task has two live leases, stale
    /// reports change nothing, a completed task never changes, and every task ends exactly
    /// once as completed, failed or cancelled.
    #[test]
    fn every_task_ends_exactly_once(ops in proptest::collection::vec(op(), 1..120)) {
        let config = Config { backoff_base_ms: 10, backoff_cap_ms: 200, ..Config::default() };
        let mut s = Scheduler::new(config.clone());
        s.handle(0, Event::Submit(spec("p", 3, 2)));
        let mut now = 0u64;
        // Every lease ever granted: (worker, task, attempt).
        let mut granted: Vec<(String, TaskId, u32)> = Vec::new();
        let mut attempts: std::collections::BTreeMap<TaskId, u32> = Default::default();
        let mut completed: std::collections::BTreeMap<TaskId, TaskState> = Default::default();
        for op in ops {
            now += 7;
            let w = |i: u8| format!("w{i}");
            match op {
                Op::Join(i) => { s.handle(now, Event::WorkerJoined { worker: w(i), capabilities: vec![Capability::Test], slots: 2 }); }
                Op::Lose(i) => { s.handle(now, Event::WorkerLost { worker: w(i) }); }
                Op::Lease(i, n) => {
                    let ask = Event::LeaseRequest(LeaseRequest { slots: n, ..leasing(&w(i)) });
                    let leases = match s.handle(now, ask).0 {
                        Reply::Lease(LeaseReply::Granted(l)) => l,
                        _ => Vec::new(),
                    };
                    prop_assert!(leases.len() <= n as usize, "{} leases for {n} slots", leases.len());
                    for l in leases {
                        let live = s.state().tasks.values().filter(|t| t.id == l.task && matches!(t.state, TaskState::Leased { .. })).count();
                        prop_assert_eq!(live, 1);
                        // A new lease is a new attempt: the fencing token of every earlier
                        // lease of this task is now stale (a batch never holds a task twice).
                        let newest = granted.iter().filter(|g| g.1 == l.task).map(|g| g.2).max();
                        prop_assert!(newest.is_none_or(|a| l.attempt > a), "lease of {} reused attempt {}", l.task, l.attempt);
                        granted.push((w(i), l.task, l.attempt));
                    }
                }
                Op::Complete(_) | Op::Fail(_) | Op::Heartbeat(_) | Op::Stale(_) if granted.is_empty() => {}
                Op::Complete(k) => {
                    let (wk, t, a) = granted[k % granted.len()].clone();
                    s.handle(now, report(&wk, &t, a, done(&t)));
                }
                Op::Fail(k) => {
                    let (wk, t, a) = granted[k % granted.len()].clone();
                    s.handle(now, report(&wk, &t, a, Outcome::failed(FailureKind::Executor, "boom")));
                }
                Op::Heartbeat(k) => {
                    let (wk, t, a) = granted[k % granted.len()].clone();
                    s.handle(now, Event::Heartbeat(Heartbeat { worker: wk, task: t, attempt: a, secret: Default::default(), progress: 0.5, message: String::new(), checkpoint: None }));
                }
                Op::Stale(k) => {
                    let (wk, t, a) = granted[k % granted.len()].clone();
                    let current = s.state().tasks.get(&t).map(|r| (r.attempt, matches!(&r.state, TaskState::Leased { worker, .. } if *worker == wk), r.reported));
                    if current.is_some_and(|(cur, held, _)| cur != a || !held) {
                        // Its own accepted report sent again is acknowledged; any other refused.
                        let repeat = current.is_some_and(|(cur, _, reported)| cur == a && reported == Some(a));
                        let before = s.state().clone();
                        let (r, _) = s.handle(now, report(&wk, &t, a, done(&t)));
                        if repeat {
                            prop_assert_eq!(r, Reply::Ack(Ack::Ok));
                        } else {
                            prop_assert!(matches!(r, Reply::Ack(Ack::Refused(_))));
                        }
                        prop_assert_eq!(s.state(), &before);
                    }
                }
                Op::Tick(dt) => { now += u64::from(dt); s.handle(now, Event::Tick); }
                Op::Restart => {
                    let bytes = serde_json::to_vec(s.state()).expect("serialize");
                    let state: State = serde_json::from_slice(&bytes).expect("deserialize");
                    s = Scheduler::restore(config.clone(), state, now);
                }
                Op::Resubmit(v) => {
                    let mut sp = spec("p", 3, 2);
                    if v == 1 { sp.stages[1].params.insert("v".into(), toml::Value::Integer(i64::from(v))); }
                    s.handle(now, Event::Submit(sp));
                }
                // Failed tasks run again: the lease scan must find them below the shards it
                // has already passed (the scheduler checks its scan against a full one).
                Op::RetryFailed => { s.handle(now, Event::RetryFailed("p".into())); }
            }
            for t in s.state().tasks.values() {
                let prev = attempts.insert(t.id.clone(), t.attempt).unwrap_or(0);
                prop_assert!(t.attempt >= prev, "attempts of {} went from {} to {}", t.id, prev, t.attempt);
                if let Some(c) = completed.get(&t.id) {
                    prop_assert_eq!(&t.state, c, "completed task {} changed", t.id);
                } else if matches!(t.state, TaskState::Completed { .. }) {
                    completed.insert(t.id.clone(), t.state.clone());
                }
            }
        }
        drain(&mut s, now);
        let rev = s.state().pipelines["p"].revision;
        for t in s.state().tasks.values() {
            prop_assert!(t.state.is_terminal(), "{} ended {:?}", t.id, t.state);
            // Every end has its time, and an attempt's start comes before it.
            prop_assert!(t.finished_ms.is_some_and(|f| f <= now + 10_000_000), "{} has no end time", t.id);
            prop_assert!(t.started_ms.is_none_or(|st| Some(st) <= t.finished_ms), "{} started after it ended", t.id);
            if t.id.revision == rev {
                prop_assert!(matches!(t.state, TaskState::Completed { .. } | TaskState::Failed { .. }), "{} {:?}", t.id, t.state);
            }
        }
    }
}

#[test]
fn a_checkpoint_survives_the_loss_of_its_worker_and_reaches_the_next_attempt() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 1, 3)));
    s.handle(0, Event::WorkerJoined { worker: "w1".into(), capabilities: vec![Capability::Test], slots: 1 });
    let l1 = grant(&mut s, 0, "w1").expect("lease");
    assert_eq!(l1.checkpoint, None);
    let ckpt = ArtifactId::of(b"step 5");
    let hb = Heartbeat {
        worker: "w1".into(),
        task: l1.task.clone(),
        attempt: l1.attempt,
        secret: Default::default(),
        progress: 0.5,
        message: "step 5/10".into(),
        checkpoint: Some(ckpt.clone()),
    };
    let (r, ch) = s.handle(10, Event::Heartbeat(hb.clone()));
    assert_eq!(r, Reply::Ack(Ack::Ok));
    assert!(ch.tasks.contains(&l1.task), "a new checkpoint must be persisted");
    assert!(ch.events.iter().any(|(_, e)| e.text.contains("checkpoint")));
    // The same checkpoint again changes nothing durable.
    assert!(s.handle(11, Event::Heartbeat(hb)).1.is_empty());
    assert_eq!(s.live(&l1.task), Some((0.5, "step 5/10")));
    s.handle(20, Event::WorkerLost { worker: "w1".into() });
    let l2 = (0..1000).find_map(|i| grant(&mut s, 40_000 + i, "w2")).expect("requeued");
    assert_eq!(l2.attempt, l1.attempt + 1);
    assert_eq!(l2.checkpoint, Some(ckpt.clone()), "the next attempt resumes from the checkpoint");
    assert!(coordinator::blobs::referenced(s.state()).contains(&ckpt), "gc must keep checkpoints");
}

#[test]
fn completions_register_lineage_and_every_transition_is_logged() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 1, 1)));
    let a = grant(&mut s, 0, "w").expect("a");
    let (_, ch) = s.handle(
        1,
        Event::Report(Report {
            worker: "w".into(),
            task: a.task.clone(),
            attempt: a.attempt,
            secret: Default::default(),
            outcome: Outcome::failed(FailureKind::Executor, "boom"),
            log: vec!["loading".into(), "error: boom".into()],
        }),
    );
    assert_eq!(ch.retried, 1);
    let texts: Vec<&str> = ch.events.iter().map(|(_, e)| e.text.as_str()).collect();
    assert!(texts.contains(&"loading") && texts.contains(&"error: boom"), "{texts:?}");
    assert!(texts.iter().any(|t| t.starts_with("attempt failed (executor): boom")), "{texts:?}");
    let a2 = (0..1000).find_map(|i| grant(&mut s, 100 + i, "w")).expect("retry");
    let out = ArtifactId::of(b"a-out");
    let (_, ch) = s.handle(2000, report("w", &a2.task, a2.attempt, Outcome::Completed(vec![out.clone()])));
    assert_eq!(ch.lineage.len(), 1);
    let l = &ch.lineage[0];
    assert_eq!((&l.id, &l.task, l.kind.as_str(), l.attempt), (&out, &a2.task, "echo", a2.attempt));
    assert_eq!(ch.finished.len(), 1, "the attempt's duration is measured");
    let b = grant(&mut s, 2001, "w").expect("b");
    assert_eq!(b.input_groups.len(), 1);
    assert_eq!((b.input_groups[0].stage.as_str(), b.input_groups[0].shard), ("a", 0));
    assert_eq!(b.input_groups[0].outputs, vec![out]);
}

#[test]
fn a_late_worker_announcement_does_not_revive_a_lost_worker_and_an_unreadable_one_is_kept_as_its_problem() {
    let mut s = Scheduler::new(Config::default());
    let info = protocol::msg::WorkerInfo {
        worker: "w".into(),
        capabilities: vec![Capability::Sim, Capability::Render],
        slots: 3,
        gpus: 1,
        metrics_addr: Some("127.0.0.1:1".into()),
        version: "x".into(),
        kinds: vec!["collect".into()],
    };
    s.handle(0, Event::WorkerJoined { worker: "w".into(), capabilities: vec![], slots: 0 });
    // An announcement of another build is kept as the worker's problem, until it says what it is.
    s.handle(1, Event::WorkerUnreadable { worker: "w".into(), problem: "wire version 2".into() });
    assert_eq!(s.workers().get("w").and_then(|w| w.problem.as_deref()), Some("wire version 2"));
    s.handle(1, Event::WorkerInfo(info.clone()));
    let w = s.workers().get("w").expect("joined");
    assert_eq!((w.slots, w.capabilities.len(), w.problem.as_deref()), (3, 2, None));
    s.handle(2, Event::WorkerLost { worker: "w".into() });
    assert!(matches!(s.handle(3, Event::WorkerInfo(info)).0, Reply::Refused(_)));
    let late = Event::WorkerUnreadable { worker: "w".into(), problem: "late".into() };
    assert!(matches!(s.handle(3, late).0, Reply::Refused(_)));
    assert!(s.workers().is_empty());
}

#[test]
fn a_restored_backoff_ends_within_the_longest_backoff_whatever_clock_wrote_it() {
    let config = Config::default();
    let mut s = Scheduler::new(config.clone());
    s.handle(0, Event::Submit(spec("p", 1, 3)));
    let l = grant(&mut s, 0, "w").expect("lease");
    s.handle(1, report("w", &l.task, l.attempt, Outcome::failed(FailureKind::Transport, "lost")));
    // The store of a run whose wall clock was a day ahead of this one's.
    let mut state = s.state().clone();
    let t = state.tasks.get_mut(&l.task).expect("task");
    t.state = TaskState::Ready { not_before_ms: 86_400_000 };
    let now = 10_000;
    let mut s = Scheduler::restore(config.clone(), state, now);
    assert!(grant(&mut s, now + config.backoff_cap_ms - 1, "w").is_none(), "a backoff may still run its course");
    let again = grant(&mut s, now + config.backoff_cap_ms, "w").expect("leased within the longest backoff");
    assert_eq!((again.task, again.attempt), (l.task, 2));
}

fn asked(worker: &str, request: u64, capacity: u32) -> Event {
    Event::LeaseRequest(LeaseRequest {
        worker: worker.into(),
        capabilities: vec![Capability::Test],
        slots: 1,
        request,
        capacity,
        ..Default::default()
    })
}

fn granted(r: Reply) -> Option<protocol::msg::Lease> {
    match r {
        Reply::Lease(LeaseReply::Granted(l)) => l.into_iter().next(),
        _ => None,
    }
}

#[test]
fn a_lease_request_asked_again_gets_the_lease_it_was_granted_and_a_worker_holds_at_most_its_slots() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 4, 0)));
    let first = granted(s.handle(0, asked("w", 7, 2)).0).expect("a lease");
    // Its reply was lost: the same request again is the same lease, and nothing changes.
    let (r, ch) = s.handle(5, asked("w", 7, 2));
    let again = granted(r).expect("the lease again");
    assert_eq!((&again.task, again.attempt), (&first.task, first.attempt));
    assert!(ch.is_empty() && ch.regranted == 1, "{ch:?}");
    assert_eq!(s.leases_of("w"), 1);
    let second = granted(s.handle(10, asked("w", 8, 2)).0).expect("a second slot's lease");
    assert_ne!(second.task, first.task);
    // Two slots, two leases: a third request gets no work, whatever its id.
    let (r, ch) = s.handle(20, asked("w", 9, 2));
    assert!(granted(r).is_none() && ch.at_capacity == 1, "a third lease for a worker of two slots");
    // Another worker's request with the same id is its own.
    let other = granted(s.handle(20, asked("v", 7, 2)).0).expect("another worker's lease");
    assert!(other.task != first.task && other.task != second.task);
    // A report frees its slot.
    s.handle(30, report("w", &first.task, first.attempt, done(&first.task)));
    let third = granted(s.handle(40, asked("w", 9, 2)).0).expect("a lease once a slot is free");
    assert!(third.task != first.task && third.task != second.task && third.task != other.task);
    // Once the attempt ended, its request asked again gets new work (or none), never it.
    let late = granted(s.handle(50, asked("w", 7, 3)).0);
    assert!(late.as_ref().is_none_or(|l| l.task != first.task), "{late:?}");
}

#[test]
fn a_request_for_several_leases_gets_up_to_its_count_within_the_capacity_and_asked_again_the_same_ones() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 10, 0)));
    let many =
        |request, slots, capacity| Event::LeaseRequest(LeaseRequest { slots, request, capacity, ..leasing("w") });
    let leases = |r: Reply| match r {
        Reply::Lease(LeaseReply::Granted(l)) => l,
        other => panic!("no leases: {other:?}"),
    };
    // Three asked, a capacity of five: three leases, each a task of its own, in shard order.
    let first = leases(s.handle(0, many(1, 3, 5)).0);
    let shards: Vec<u32> = first.iter().map(|l| l.task.shard).collect();
    assert_eq!(shards, vec![0, 1, 2]);
    assert_eq!(s.leases_of("w"), 3);
    // Its reply was lost: asked again, the same three, and nothing changes.
    let (r, ch) = s.handle(5, many(1, 3, 5));
    let again = leases(r);
    let key = |v: &[protocol::msg::Lease]| v.iter().map(|l| (l.task.clone(), l.attempt)).collect::<Vec<_>>();
    assert_eq!(key(&again), key(&first));
    assert!(ch.is_empty() && ch.regranted == 3, "{ch:?}");
    // Four more asked with room for two: two.
    let second = leases(s.handle(10, many(2, 4, 5)).0);
    assert_eq!(second.iter().map(|l| l.task.shard).collect::<Vec<_>>(), vec![3, 4]);
    let (r, ch) = s.handle(20, many(3, 4, 5));
    assert!(matches!(r, Reply::Lease(LeaseReply::NoWork)) && ch.at_capacity == 1, "{r:?}");
    // No bound: at most what a request may be granted, and never more than there is.
    let rest = leases(s.handle(30, Event::LeaseRequest(LeaseRequest { slots: 1000, request: 4, ..leasing("v") })).0);
    assert_eq!(rest.len(), 5, "the five tasks left");
    // Every lease's report is its own: each completes its task.
    for l in first.iter().chain(&second).chain(&rest) {
        let worker = if rest.contains(l) { "v" } else { "w" };
        let (r, _) = s.handle(40, report(worker, &l.task, l.attempt, done(&l.task)));
        assert_eq!(r, Reply::Ack(Ack::Ok), "{}", l.task);
    }
    assert!(
        s.state().tasks.values().filter(|t| t.id.stage == "a").all(|t| matches!(t.state, TaskState::Completed { .. }))
    );
}

#[test]
fn a_report_sent_again_is_acknowledged_as_the_first_was_and_applied_once() {
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 1, 2)));
    let l = grant(&mut s, 0, "w").expect("lease");
    let (r, ch) = s.handle(10, report("w", &l.task, l.attempt, done(&l.task)));
    assert!(matches!(r, Reply::Ack(Ack::Ok)) && !ch.is_empty());
    let (r, ch) = s.handle(20, report("w", &l.task, l.attempt, done(&l.task)));
    assert!(matches!(r, Reply::Ack(Ack::Ok)), "{r:?}");
    assert!(ch.is_empty() && ch.duplicate_reports == 1 && ch.stale == 0, "{ch:?}");
    // A failure reported twice is one failed attempt: one retry spent, not two.
    let mut s = Scheduler::new(Config::default());
    s.handle(0, Event::Submit(spec("p", 1, 2)));
    let l = grant(&mut s, 0, "w").expect("lease");
    let failed = || Outcome::failed(FailureKind::Transport, "lost");
    s.handle(10, report("w", &l.task, l.attempt, failed()));
    let (r, ch) = s.handle(20, report("w", &l.task, l.attempt, failed()));
    assert!(matches!(r, Reply::Ack(Ack::Ok)) && ch.is_empty(), "{r:?} {ch:?}");
    assert_eq!(s.state().tasks[&l.task].retries_used, 1);
    // The report of an attempt whose lease expired was never accepted: it stays refused.
    let l2 = grant(&mut s, 100_000, "w").expect("the retry");
    s.handle(200_000, Event::Tick);
    let (r, ch) = s.handle(200_001, report("w", &l2.task, l2.attempt, done(&l2.task)));
    assert!(matches!(r, Reply::Ack(Ack::Refused(_))) && ch.stale == 1, "{r:?}");
}
