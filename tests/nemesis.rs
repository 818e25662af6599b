//! The nemesis: a pipeline of 1,000+ tasks with an input every task reads and a multi-chunk
//! output, and 16 tasks of 3 s that a frozen worker wakes up in the middle of (a 5 s freeze
//! outlasts their 4 s heartbeat deadline, so its stale heartbeats and reports meet the next
//! attempt's lease: fencing is what refuses them; with fencing off the checker fails), on
//! 4 worker daemons, each on a host of its own and the coordinator on a fifth (network
//! namespaces on one switch, `common::net`), while a nemesis kills workers with SIGKILL,
//! freezes them with SIGSTOP/SIGCONT, kills and restarts the coordinator, runs artifact gc,
//! cuts a host (a worker's, or the coordinator's) off the network for 1 to 4 s, and slows a
//! worker host's uplink to 8 Mbit/s for 2 to 6 s (its heartbeats queue behind its uploads). Then a
//! checker reads the whole history from the store and verifies: every task completed
//! exactly once, no result accepted from a fenced attempt, every artifact's bytes match its
//! id, every downstream task read the accepted outputs, and nothing seen acknowledged was
//! lost.
//!
//! `make test` runs it for about a minute; `make soak SOAK_SECS=N` keeps the nemesis going
//! for N seconds over as many pipelines as fit (`G2A_SOAK_SECS`), and prints the figures.
//! Delays and packet loss are not among its faults: this kernel has no `netem`; the slow
//! uplink is a token bucket.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

mod common;

use common::{Cluster, History, TOKEN, echoed_inputs, signal};
use protocol::ArtifactId;
use protocol::msg::{Control, ControlReply};

const WORKERS: usize = 4;
/// How long a frozen worker stays frozen: past the 3 s tasks' 4 s heartbeat deadline.
const FREEZE: Duration = Duration::from_millis(5000);
/// The coordinator's host; worker `w{i}` runs on host `h{i}`.
const COORDINATOR: &str = "coordinator";

/// Round `round`'s pipeline: its parameters differ from every other round's by `round`, so
/// no task of it is served from an earlier round's cache.
fn pipeline(name: &str, shards: u32, round: u64) -> String {
    format!(
        r#"
name = "{name}"
[[stages]]
name = "seed"
kind = "big_output"
requires = ["test"]
retries = 20
[stages.params]
bytes = {bytes}
[[stages]]
name = "work"
kind = "sleep"
inputs = ["seed"]
shards = {shards}
requires = ["test"]
retries = 20
heartbeat_timeout_ms = 2000
[stages.params]
ms = {work_ms}
[[stages]]
name = "long"
kind = "sleep"
shards = 16
requires = ["test"]
retries = 20
heartbeat_timeout_ms = 4000
[stages.params]
ms = {long_ms}
[[stages]]
name = "reduce"
kind = "echo"
inputs = ["work"]
requires = ["test"]
retries = 20
heartbeat_timeout_ms = 5000
"#,
        bytes = 6_000_000 + round,
        work_ms = 100 + round,
        long_ms = 3000 + round,
    )
}

/// A small deterministic generator for the nemesis's choices.
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % n
    }
}

#[derive(Default, Debug)]
struct Faults {
    worker_kills: u32,
    freezes: u32,
    coordinator_restarts: u32,
    gc_runs: u32,
    partitions: u32,
    coordinator_partitions: u32,
    slow_links: u32,
}

fn host(i: usize) -> String {
    format!("h{i}")
}

fn add_worker(c: &mut Cluster, i: usize) -> usize {
    c.add_worker_on(Some(&host(i)), &format!("w{i}"), "test", 2, &[], std::process::Stdio::null())
}

/// Replaces worker `i` (id `w{i}`, same data folder) with a new process.
fn respawn(c: &mut Cluster, i: usize) {
    let _ = c.workers[i].kill();
    let _ = c.workers[i].wait();
    let n = add_worker(c, i);
    c.workers.swap(i, n);
    c.workers.pop();
}

/// Runs one pipeline under the nemesis until it is done; returns what the status showed
/// completed along the way (task name, attempt, outputs).
fn under_nemesis(
    c: &mut Cluster,
    name: &str,
    total: u64,
    rng: &mut Rng,
    faults: &mut Faults,
    limit: Duration,
) -> BTreeMap<String, (u64, serde_json::Value)> {
    let mut seen: BTreeMap<String, (u64, serde_json::Value)> = BTreeMap::new();
    let t = Instant::now();
    let mut frozen: Option<(usize, Instant)> = None;
    let mut cut: Option<(String, Instant, Duration)> = None;
    let mut slow: Option<(String, Instant, Duration)> = None;
    let hosts = c.hosts.clone().expect("the nemesis's hosts");
    let mut plan: Vec<u64> = Vec::new();
    loop {
        if let Some(s) = c.status() {
            let p = s["pipelines"].as_array().into_iter().flatten().find(|p| p["name"] == name);
            let tasks = p.map(|p| p["tasks"].as_array().cloned().unwrap_or_default()).unwrap_or_default();
            for task in tasks.iter().filter(|t| t["state"] == "completed") {
                let key = task["name"].as_str().expect("name").to_string();
                let now = (task["attempt"].as_u64().expect("attempt"), task["outputs"].clone());
                if let Some(before) = seen.get(&key) {
                    assert_eq!(before, &now, "{key}: a completion seen acknowledged changed");
                }
                seen.insert(key, now);
            }
            let done = tasks.iter().filter(|t| t["state"] == "completed").count() as u64;
            let failed: Vec<&serde_json::Value> = tasks.iter().filter(|t| t["state"] == "failed").collect();
            assert!(failed.is_empty(), "tasks failed for good under the nemesis: {failed:?}");
            if done == total {
                break;
            }
        }
        assert!(t.elapsed() < limit, "{name} did not finish within {limit:?} under the nemesis ({faults:?})");
        if let Some((i, since)) = frozen
            && since.elapsed() > FREEZE
        {
            signal(&c.workers[i], "-CONT");
            frozen = None;
        }
        if let Some((h, since, length)) = &cut
            && since.elapsed() > *length
        {
            hosts.heal(h);
            cut = None;
        }
        if let Some((h, since, length)) = &slow
            && since.elapsed() > *length
        {
            hosts.unlimit(h);
            slow = None;
        }
        std::thread::sleep(Duration::from_millis(1000 + rng.below(1500)));
        // Each of the six faults once in every round of six, in a random order.
        if plan.is_empty() {
            plan = vec![0, 1, 2, 3, 4, 5];
            for k in (1..plan.len()).rev() {
                plan.swap(k, rng.below(k as u64 + 1) as usize);
            }
        }
        match plan.pop().unwrap_or(0) {
            0 => {
                let i = rng.below(WORKERS as u64) as usize;
                if frozen.is_some_and(|(f, _)| f == i) {
                    continue;
                }
                respawn(c, i);
                faults.worker_kills += 1;
            }
            1 if frozen.is_none() => {
                let i = rng.below(WORKERS as u64) as usize;
                signal(&c.workers[i], "-STOP");
                frozen = Some((i, Instant::now()));
                faults.freezes += 1;
            }
            2 => {
                c.kill_coordinator();
                std::thread::sleep(Duration::from_millis(rng.below(1500)));
                c.start_coordinator();
                faults.coordinator_restarts += 1;
            }
            3 => {
                let o = c.g2a(&["artifacts", "gc", "--token", TOKEN]);
                // A gc call may meet the coordinator just restarted, or lose its answer.
                faults.gc_runs += u32::from(o.status.success());
            }
            4 if cut.is_none() => {
                // A worker's host, or one time in five the coordinator's (every worker at once).
                let k = rng.below(WORKERS as u64 + 1) as usize;
                let h = if k == WORKERS { COORDINATOR.to_string() } else { host(k) };
                hosts.partition(&h);
                faults.partitions += 1;
                faults.coordinator_partitions += u32::from(k == WORKERS);
                cut = Some((h, Instant::now(), Duration::from_millis(1000 + rng.below(3000))));
            }
            5 if slow.is_none() => {
                let h = host(rng.below(WORKERS as u64) as usize);
                hosts.limit(&h, "8mbit");
                faults.slow_links += 1;
                slow = Some((h, Instant::now(), Duration::from_millis(2000 + rng.below(4000))));
            }
            _ => {}
        }
    }
    if let Some((i, _)) = frozen {
        signal(&c.workers[i], "-CONT");
    }
    if let Some((h, _, _)) = cut {
        hosts.heal(&h);
    }
    if let Some((h, _, _)) = slow {
        hosts.unlimit(&h);
    }
    seen
}

/// Reads the whole history of `name` from the stopped cluster's store and checks it.
fn check(store: &std::path::Path, name: &str, seen: &BTreeMap<String, (u64, serde_json::Value)>) -> (usize, usize) {
    let history = History::open(store);
    let tasks = history.tasks(name);
    let mut by_stage: BTreeMap<&str, Vec<&protocol::msg::TaskView>> = BTreeMap::new();
    let mut events = 0;
    for t in &tasks {
        assert_eq!(t.state, "completed", "{}: {}", t.name, t.state);
        assert!(!t.cached, "{}: served from an earlier pipeline's cache, so the nemesis tested nothing of it", t.name);
        let log = history.log(&t.task);
        events += log.events.len();
        let completions: Vec<u32> =
            log.events.iter().filter(|e| e.text.starts_with("completed:")).map(|e| e.attempt).collect();
        assert_eq!(completions, vec![t.attempt], "{}: completed {completions:?}, its attempt is {}", t.name, t.attempt);
        let leases: Vec<u32> =
            log.events.iter().filter(|e| e.text.starts_with("leased by")).map(|e| e.attempt).collect();
        assert!(leases.windows(2).all(|w| w[0] < w[1]), "{}: attempts not increasing: {leases:?}", t.name);
        // The accepted result is the final attempt's: fenced attempts' results never count.
        for id in &t.outputs {
            let ControlReply::Lineage(l) = history.0.call(&Control::Lineage { id: id.clone() }) else {
                panic!("no lineage for {id}")
            };
            assert_eq!((&l.task, l.attempt), (&t.task, t.attempt), "{id}: registered by another attempt");
        }
        if let Some((attempt, outputs)) = seen.get(&t.name) {
            let now = serde_json::to_value(&t.outputs).expect("outputs");
            assert_eq!(
                (*attempt, outputs),
                (u64::from(t.attempt), &now),
                "{}: an acknowledged completion was lost",
                t.name
            );
        }
        by_stage.entry(t.task.stage.as_str()).or_default().push(t);
    }
    // Every artifact's bytes match its id.
    let listed = history.0.artifacts().list().expect("list");
    for (id, _) in &listed {
        assert_eq!(&ArtifactId::of(&history.bytes(id)), id, "an artifact's bytes do not match its id");
    }
    // Every downstream task read the accepted outputs, in shard order.
    let seed = &by_stage["seed"][0].outputs;
    let mut work = by_stage["work"].clone();
    work.sort_by_key(|t| t.task.shard);
    for t in &work {
        let read_inputs = echoed_inputs(&history.bytes(&t.outputs[0]));
        assert_eq!(read_inputs, vec![seed[0].to_string()], "{} read another seed", t.name);
    }
    let reduce = by_stage["reduce"][0];
    let accepted: Vec<String> = work.iter().map(|t| t.outputs[0].to_string()).collect();
    assert_eq!(
        echoed_inputs(&history.bytes(&reduce.outputs[0])),
        accepted,
        "the reduce task read other outputs than were accepted"
    );
    (events, listed.len())
}

#[test]
fn a_pipeline_under_a_nemesis_completes_every_task_exactly_once_and_loses_nothing() {
    let soak = std::env::var("G2A_SOAK_SECS").ok().and_then(|s| s.parse::<u64>().ok());
    // gc at a minimum age of 0 keeps only what is referenced, so every gc run races the
    // reports in flight: that is how the nemesis once found gc removing an output accepted
    // after gc read its references (the coordinator now reads them again, with reports held
    // off, before it removes anything).
    let hosts: Vec<String> = std::iter::once(COORDINATOR.to_string()).chain((0..WORKERS).map(host)).collect();
    let hosts: Vec<&str> = hosts.iter().map(String::as_str).collect();
    let mut c = Cluster::on_hosts("nemesis", &hosts, &["--gc-min-age-secs", "0"]);
    for i in 0..WORKERS {
        add_worker(&mut c, i);
    }
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut faults = Faults::default();
    let started = Instant::now();
    let mut round = 0;
    let mut tasks = 0u64;
    loop {
        round += 1;
        let name = format!("nemesis{round}");
        let shards = 1000;
        c.submit(&pipeline(&name, shards, round));
        let seen =
            under_nemesis(&mut c, &name, u64::from(shards) + 18, &mut rng, &mut faults, Duration::from_secs(240));
        tasks += u64::from(shards) + 18;
        // The checker reads the store of a stopped coordinator; it restarts after.
        c.kill_coordinator();
        let (events, artifacts) = check(c.store.path(), &name, &seen);
        c.start_coordinator();
        eprintln!(
            "nemesis round {round}: {} tasks, {events} history events, {artifacts} artifacts; {} worker kills, \
             {} freezes, {} coordinator restarts, {} gc runs, {} partitions ({} of the coordinator), {} slow \
             links so far; checker: every promise held",
            shards + 18,
            faults.worker_kills,
            faults.freezes,
            faults.coordinator_restarts,
            faults.gc_runs,
            faults.partitions,
            faults.coordinator_partitions,
            faults.slow_links
        );
        if soak.is_none_or(|secs| started.elapsed() >= Duration::from_secs(secs)) {
            break;
        }
    }
    println!(
        "nemesis: {round} pipelines, {tasks} tasks in {:.0} s; {} worker kills (SIGKILL), {} freezes (SIGSTOP \
         5 s), {} coordinator restarts (SIGKILL), {} gc runs, {} partitions of 1-4 s ({} of the coordinator's \
         host), {} slow links (8 Mbit/s for 2-6 s); checker: every task completed exactly once, no fenced result accepted, every artifact matches its \
         id, every downstream task read the accepted outputs, no acknowledged completion lost",
        started.elapsed().as_secs_f64(),
        faults.worker_kills,
        faults.freezes,
        faults.coordinator_restarts,
        faults.gc_runs,
        faults.partitions,
        faults.coordinator_partitions,
        faults.slow_links
    );
    assert!(
        faults.worker_kills > 0
            && faults.freezes > 0
            && faults.coordinator_restarts > 0
            && faults.gc_runs > 0
            && faults.partitions > 0
            && faults.slow_links > 0,
        "the nemesis did not do each of its faults: {faults:?}"
    );
}
