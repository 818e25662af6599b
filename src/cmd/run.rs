//! `g2a run FILE`: the one-command pipeline. Starts a local cluster on loopback (the
//! coordinator in this process with its store in `--out`, N worker daemons as child
//! processes, restarted if they die), submits the pipeline, shows live progress, writes the
//! report, prints the tables and stops the cluster. The store persists, so a rerun takes
//! the tasks whose key is unchanged from its cache (`--fresh` starts empty). `--quick` merges every stage's `params.quick` table over its parameters: the
//! same file with smaller numbers. `--stages a,b` runs those stages and the stages they
//! read from, not the whole file.

use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::Args;
use protocol::PipelineSpec;
use protocol::msg::{Control, ControlReply};

use super::cluster::ClusterArgs;

/// `g2a run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The pipeline file.
    file: PathBuf,
    /// Worker daemons to start (each runs sim, render, train and test tasks, one at a time;
    /// logs in `--out`/worker-N.log).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Use each stage's `params.quick` overrides.
    #[arg(long)]
    quick: bool,
    /// Folder of the store, the workers' data and the report.
    #[arg(long, default_value = "out/run")]
    out: PathBuf,
    /// HTTP address of the coordinator's metrics and dashboard (`off` for none).
    #[arg(long, default_value = "127.0.0.1:0")]
    http: String,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
    /// Start from an empty store. Without it, a store left in `--out` by an earlier run is
    /// reused, so tasks whose key is unchanged (the same data, the same training) come from
    /// its cache and only what changed runs again.
    #[arg(long)]
    fresh: bool,
    /// Only this paired comparison in the report, FIRST:SECOND by policy name (repeatable;
    /// as `g2a report --compare`).
    #[arg(long, value_name = "FIRST:SECOND")]
    compare: Vec<String>,
    /// Only these stages (comma-separated) and the stages their inputs come from, however
    /// far back: one comparison of a long file, say, whose other stages are not needed
    /// (those already run in this store come from its cache).
    #[arg(long, value_delimiter = ',', value_name = "STAGE,...")]
    stages: Vec<String>,
}

/// How to start the embedded cluster's worker daemons.
struct LocalWorkers {
    exe: PathBuf,
    cluster: String,
    endpoint: String,
    /// The cluster token, handed to each worker in its environment (never on its command line,
    /// which every user of the host can read).
    token: String,
    out: PathBuf,
    /// Threads of each worker's training tasks: the host's cores divided among the workers.
    threads: usize,
}

impl LocalWorkers {
    /// Starts worker `i` (log in `out/worker-i.log`).
    fn spawn(&self, i: usize) -> anyhow::Result<Child> {
        let log_path = self.out.join(format!("worker-{i}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let id = format!("local-{i}");
        let data = self.out.join(format!("worker-{i}"));
        worker_daemon(&self.exe, &self.cluster, &self.endpoint, &self.token, &id, "sim,render,train,test", &data)
            .args(["--metrics", "127.0.0.1:0", "--threads", &self.threads.to_string()])
            .args(["--log-format", super::LOG_FORMAT.get().copied().unwrap_or("human")])
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .context("starting a worker daemon")
    }
}

/// `exe`'s `g2a worker` as a child of this process: one slot of `caps`, stopping when this
/// process exits, its token in its environment (never on its command line, which every user
/// of the host can read). Callers add its metrics address, threads and output.
pub(super) fn worker_daemon(
    exe: &std::path::Path,
    cluster: &str,
    endpoint: &str,
    token: &str,
    id: &str,
    caps: &str,
    data_dir: &std::path::Path,
) -> Command {
    let mut cmd = Command::new(exe);
    cmd.args(["worker", "--cluster", cluster, "--connect", endpoint, "--id", id])
        .args(["--caps", caps, "--slots", "1", "--exit-with-parent", "--data-dir"])
        .arg(data_dir)
        .env("G2A_TOKEN", token);
    cmd
}

/// A token for a local cluster, from the system's random source: 32 hex digits.
fn fresh_token() -> anyhow::Result<String> {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes).map_err(|e| anyhow::anyhow!("the system's random source failed: {e}"))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// A local cluster on loopback: the coordinator in this process with its store in
/// `out/store`, worker daemons as child processes of this binary (as on a real cluster),
/// started once the coordinator has accepted the pipeline and restarted when one dies (a
/// driver crash, say; the scheduler retries its task).
pub struct LocalCluster {
    service: coordinator::service::Service,
    local: Arc<LocalWorkers>,
    workers: usize,
    children: Arc<Mutex<Vec<Child>>>,
    stop: Arc<AtomicBool>,
    supervisor: std::thread::JoinHandle<()>,
    /// How clients reach it (with its token).
    pub args: ClusterArgs,
}

impl LocalCluster {
    /// Starts the coordinator; `fresh` empties the store first. Its `workers` daemons start
    /// with the first pipeline it accepts ([`LocalCluster::run_pipeline`]).
    pub fn start(workers: usize, out: &std::path::Path, http: &str, fresh: bool) -> anyhow::Result<Self> {
        anyhow::ensure!(workers >= 1, "--workers must be at least 1");
        let store = out.join("store");
        if fresh && store.exists() {
            std::fs::remove_dir_all(&store).with_context(|| format!("clearing {}", store.display()))?;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let cluster = format!("run-{}", std::process::id());
        let token = fresh_token()?;
        let service = coordinator::service::Service::start(coordinator::service::ServiceConfig {
            cluster: cluster.clone(),
            listen: vec![endpoint.clone()],
            connect: Vec::new(),
            store: store.clone(),
            token: protocol::Token::new(token.clone()),
            open_reads: true,
            zenoh_config: None,
            tick_ms: 100,
            http: (http != "off").then(|| http.to_string()),
            group_commit: true,
            scheduler: coordinator::Config::default(),
            store_faults: Default::default(),
            check: super::cluster::submission_check()?,
            limits: coordinator::service::Limits::default(),
        })
        .with_context(|| format!("starting the embedded coordinator with store {}", store.display()))?;
        if let Some(addr) = service.http_addr() {
            eprintln!("embedded cluster `{cluster}` on {endpoint}; dashboard at http://{addr}/ (metrics at /metrics)");
        }
        let exe = std::env::current_exe().context("locating the g2a binary to start workers")?;
        let local = Arc::new(LocalWorkers {
            exe,
            cluster: cluster.clone(),
            endpoint: endpoint.clone(),
            token: token.clone(),
            out: out.to_path_buf(),
            threads: trainer::train::threads_for(workers),
        });
        let children: Arc<Mutex<Vec<Child>>> = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let supervisor = {
            let (children, stop, local) = (children.clone(), stop.clone(), local.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(500));
                    let Ok(mut kids) = children.lock() else { return };
                    for (i, child) in kids.iter_mut().enumerate() {
                        if let Ok(Some(status)) = child.try_wait() {
                            eprintln!("worker local-{i} exited ({status}); starting it again");
                            match local.spawn(i) {
                                Ok(c) => *child = c,
                                Err(e) => eprintln!("could not restart worker local-{i}: {e:#}"),
                            }
                        }
                    }
                }
            })
        };
        let args = ClusterArgs {
            cluster,
            connect: vec![endpoint],
            zenoh_config: None,
            timeout: 10,
            token: Some(token.clone()),
        };
        Ok(LocalCluster { service, local, workers, children, stop, supervisor, args })
    }

    /// Submits `spec`, starts the worker daemons if they are not running yet, and follows
    /// the pipeline (progress bars) until it finishes. A refused submission starts nothing.
    pub fn run_pipeline(&self, spec: PipelineSpec) -> anyhow::Result<()> {
        let name = spec.name.clone();
        match super::cluster::client_call(&self.args, &Control::Submit { spec })? {
            ControlReply::Ok(msg) => eprintln!("{msg}"),
            ControlReply::Refused(m) => bail!("the pipeline was not submitted: {m}"),
            other => bail!("the embedded coordinator gave an unexpected reply to the submission: {other:?}"),
        }
        self.start_workers()?;
        super::observe::watch_pipelines(&self.args, Some(&name), 500, false)
    }

    fn start_workers(&self) -> anyhow::Result<()> {
        let mut kids = self.children.lock().map_err(|_| anyhow::anyhow!("the worker supervisor panicked"))?;
        if kids.is_empty() {
            std::fs::create_dir_all(&self.local.out)?;
            for i in 0..self.workers {
                kids.push(self.local.spawn(i)?);
            }
        }
        Ok(())
    }

    /// Stops the workers and the coordinator.
    pub fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.supervisor.join();
        if let Ok(mut kids) = self.children.lock() {
            for c in kids.iter_mut() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
        self.service.close();
    }
}

/// Runs `g2a run`.
pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let spec = super::cluster::load_checked(&a.file, a.quick, &a.stages)?;
    let compare = super::report::parse_compare(&a.compare)?;
    let cluster = LocalCluster::start(a.workers, &a.out, &a.http, a.fresh)?;
    let name = spec.name.clone();
    // A pipeline that evaluates nothing (data or training only) ends at its last task.
    if !spec.stages.iter().any(|s| s.kind == "eval" || s.kind == "chain") {
        let done = cluster.run_pipeline(spec);
        cluster.stop();
        done?;
        if a.json {
            outln!("{}", serde_json::json!({ "pipeline": name, "report": null }))?;
        }
        eprintln!(
            "pipeline `{name}` finished; it has no `eval` or `chain` stage, so no report (`g2a artifacts ls --store {}` lists its outputs)",
            a.out.join("store").display()
        );
        return Ok(());
    }
    let report = cluster.run_pipeline(spec).and_then(|()| {
        let got = super::report::collect(super::report::Source::cluster(&cluster.args)?, &name)?;
        let mut r = got.report(&name)?;
        // A comparison the report cannot make still leaves the whole report written.
        let narrowed = r.compare(&compare);
        super::report::write(&r, &got.previews, &a.out)?;
        narrowed.map_err(|e| anyhow::anyhow!("{e}; {} has every comparison", a.out.join("report.md").display()))?;
        Ok(r)
    });
    cluster.stop();
    let report = report?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        super::write_stdout(report.markdown().as_bytes())?;
        eprintln!("wrote {} and {}", a.out.join("report.md").display(), a.out.join("report.json").display());
    }
    Ok(())
}
