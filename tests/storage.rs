//! Fail-stop storage end to end: a coordinator whose store fails (on purpose, or because its
//! disk is full) stops without acknowledging what is not durable; started again on the same
//! store, it finishes the pipeline with every task completed exactly once and every
//! downstream task given the outputs the store accepted.

use std::time::{Duration, Instant};

mod common;

use common::{Cluster, History, echoed_inputs};

const TASKS: u64 = 41;

fn coordinator_log(c: &Cluster) -> String {
    std::fs::read_to_string(c.store.path().join("coordinator.log")).unwrap_or_default()
}

/// Waits until `completed` tasks of the pipeline have completed.
fn wait_completed(c: &Cluster, completed: u64) {
    let t = Instant::now();
    while c.counts("durable").get("completed").copied().unwrap_or(0) < completed {
        assert!(t.elapsed() < Duration::from_secs(60), "no progress: {:?}", c.counts("durable"));
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The coordinator exits on its own, non-zero, its log saying it stopped and `why`; started
/// again without the fault, it finishes the pipeline, each task completed once.
fn stops_then_resumes(c: &mut Cluster, why: &str) {
    let t = Instant::now();
    let exit = loop {
        if let Some(exit) = c.coordinator.as_mut().expect("a coordinator").try_wait().expect("its status") {
            break exit;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the coordinator went on after its store failed ({:?}); its log:\n{}",
            c.counts("durable"),
            coordinator_log(c)
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = coordinator_log(c);
    assert!(!exit.success(), "it stopped with {exit}:\n{log}");
    assert!(log.contains("the coordinator stopped") && log.contains(why), "{log}");
    c.coordinator = None;
    c.coordinator_env.clear();
    c.start_coordinator();
    let counts = c.wait_done("durable", TASKS, Duration::from_secs(120));
    assert_eq!(counts.get("completed").copied(), Some(TASKS), "{counts:?}");
    completed_once_on_the_accepted_inputs(c);
}

/// Every task completed exactly once in the store's history, and the reduce task read the
/// outputs the store holds for the work tasks, in shard order. Stops the coordinator to read
/// its store.
fn completed_once_on_the_accepted_inputs(c: &mut Cluster) {
    c.kill_coordinator();
    let history = History::open(c.coordinator_store.as_deref().unwrap_or(c.store.path()));
    let mut tasks = history.tasks("durable");
    assert_eq!(tasks.len() as u64, TASKS);
    for t in &tasks {
        let n = history.completions(&t.task).len();
        assert_eq!(n, 1, "task {} completed {n} times in the store's history", t.name);
    }
    tasks.sort_by_key(|t| t.task.shard);
    let accepted: Vec<String> =
        tasks.iter().filter(|t| t.task.stage == "work").map(|t| t.outputs[0].to_string()).collect();
    let reduce = tasks.iter().find(|t| t.task.stage == "reduce").expect("the reduce task");
    let read = echoed_inputs(&history.bytes(&reduce.outputs[0]));
    assert_eq!(read, accepted, "the reduce task read other outputs than the store accepted");
}

/// The 15th write, as the flush test's 15th flush: the coordinator writes each batch of the
/// events it takes together once, so a loaded host (CI's, running the other tests beside this
/// one) takes more events a write and makes fewer writes for the whole pipeline; at `write:40`
/// one CI run finished all 41 tasks before a 40th write.
#[test]
fn a_failed_store_write_stops_the_coordinator_and_a_restart_finishes_the_work_once() {
    let mut c = Cluster::configured("failwrite", &[], &[("G2A_FAULT_STORE", "write:15")], None);
    c.add_worker("w0", "test");
    c.add_worker("w1", "test");
    c.submit(&common::work_then_reduce("durable", 40, 150));
    stops_then_resumes(&mut c, "write 15 failed on purpose");
}

#[test]
fn a_failed_store_flush_stops_the_coordinator_and_a_restart_finishes_the_work_once() {
    let mut c = Cluster::configured("failflush", &[], &[("G2A_FAULT_STORE", "flush:15")], None);
    c.add_worker("w0", "test");
    c.add_worker("w1", "test");
    c.submit(&common::work_then_reduce("durable", 40, 150));
    stops_then_resumes(&mut c, "flush 15 failed on purpose");
}

/// A tmpfs mounted for one test, unmounted when dropped.
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(at: std::path::PathBuf, size: &str) -> Self {
        std::fs::create_dir_all(&at).expect("mount point");
        let o = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&at)
            .output()
            .expect("mount");
        assert!(
            o.status.success(),
            "this test mounts a {size} tmpfs to fill a disk, which needs root (CI runs as root): {}",
            String::from_utf8_lossy(&o.stderr)
        );
        SmallDisk(at)
    }

    /// Writes a file until the disk is full.
    fn fill(&self) {
        use std::io::Write;
        let mut f = std::fs::File::create(self.0.join("filler")).expect("filler");
        let chunk = vec![0u8; 16 << 10];
        while f.write_all(&chunk).and_then(|()| f.flush()).is_ok() {}
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_stops_the_coordinator_and_once_space_is_freed_a_restart_finishes_the_work_once() {
    let root = tempfile::tempdir().expect("tmp");
    let disk = SmallDisk::mount(root.path().join("disk"), "16m");
    let store = disk.0.join("store");
    let mut c = Cluster::configured("fulldisk", &[], &[], Some(store));
    c.add_worker("w0", "test");
    c.add_worker("w1", "test");
    c.submit(&common::work_then_reduce("durable", 40, 150));
    wait_completed(&c, 8);
    disk.fill();
    let t = Instant::now();
    while c.coordinator.as_mut().expect("a coordinator").try_wait().expect("its status").is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the coordinator went on with a full disk ({:?}); its log:\n{}",
            c.counts("durable"),
            coordinator_log(&c)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::fs::remove_file(disk.0.join("filler")).expect("free the disk");
    stops_then_resumes(&mut c, "No space left on device");
}
