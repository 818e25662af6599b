//! `g2a run FILE`: the one-command pipeline. Starts a local cluster on loopback (the
//! coordinator in this process with its store in `--out`, N worker daemons as child
//! processes, restarted if they die), submits the pipeline, shows live progress, writes the
//! report, prints the tables and stops the cluster. The store persists, so a rerun takes
//! the tasks whose key is unchanged from its cache (`--fresh` starts empty). `--quick` merges every stage's `params.quick` table over its parameters: the
//! same file with smaller numbers.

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
}

/// How to start the embedded cluster's worker daemons.
struct LocalWorkers {
    exe: PathBuf,
    cluster: String,
    endpoint: String,
    out: PathBuf,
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
        Command::new(&self.exe)
            .args(["worker", "--cluster", &self.cluster, "--connect", &self.endpoint, "--id", &format!("local-{i}")])
            .args(["--caps", "sim,render,train,test", "--slots", "1", "--metrics", "127.0.0.1:0", "--data-dir"])
            .arg(self.out.join(format!("worker-{i}")))
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .context("starting a worker daemon")
    }
}

/// Applies (`quick`) or drops each stage's `params.quick` table.
pub fn resolve_quick(spec: &mut PipelineSpec, quick: bool) -> anyhow::Result<()> {
    for stage in &mut spec.stages {
        match stage.params.remove("quick") {
            Some(toml::Value::Table(t)) if quick => {
                for (k, v) in t {
                    stage.params.insert(k, v);
                }
            }
            Some(toml::Value::Table(_)) => {}
            Some(other) => bail!("stage `{}`: `params.quick` must be a table, not {}", stage.name, other.type_str()),
            None => {}
        }
    }
    Ok(())
}

/// Runs `g2a run`.
pub fn run(a: RunArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.workers >= 1, "--workers must be at least 1");
    let mut spec = PipelineSpec::load(&a.file)?;
    resolve_quick(&mut spec, a.quick)?;
    super::cluster::check_stages(&spec, &a.file)?;
    let store = a.out.join("store");
    if a.fresh && store.exists() {
        std::fs::remove_dir_all(&store).with_context(|| format!("clearing {}", store.display()))?;
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cluster = format!("run-{}", std::process::id());
    let token =
        format!("{:016x}", protocol::rng::fnv1a(format!("{cluster}/{:?}", std::time::SystemTime::now()).as_bytes()));
    let service = coordinator::service::Service::start(coordinator::service::ServiceConfig {
        cluster: cluster.clone(),
        listen: vec![endpoint.clone()],
        connect: Vec::new(),
        store: store.clone(),
        token: token.clone(),
        zenoh_config: None,
        tick_ms: 100,
        http: (a.http != "off").then(|| a.http.clone()),
        group_commit: true,
        scheduler: coordinator::Config::default(),
    })
    .with_context(|| format!("starting the embedded coordinator with store {}", store.display()))?;
    if let Some(addr) = service.http_addr() {
        eprintln!("embedded cluster `{cluster}` on {endpoint}; metrics at http://{addr}/metrics");
    }
    // Worker daemons as child processes of this binary, as on a real cluster; one that dies
    // (a driver crash, say) is started again, and the scheduler retries its task.
    let exe = std::env::current_exe().context("locating the g2a binary to start workers")?;
    std::fs::create_dir_all(&a.out)?;
    let local = LocalWorkers { exe, cluster: cluster.clone(), endpoint: endpoint.clone(), out: a.out.clone() };
    let children: Vec<Child> = (0..a.workers).map(|i| local.spawn(i)).collect::<anyhow::Result<_>>()?;
    let children = Arc::new(Mutex::new(children));
    let stop = Arc::new(AtomicBool::new(false));
    let supervisor = {
        let (children, stop) = (children.clone(), stop.clone());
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
    let args =
        ClusterArgs { cluster: cluster.clone(), connect: vec![endpoint.clone()], zenoh_config: None, timeout: 10 };
    let name = spec.name.clone();
    match super::cluster::client_call(&args, &Control::Submit { token, spec })? {
        ControlReply::Ok(msg) => eprintln!("{msg}"),
        other => bail!("the embedded coordinator refused the pipeline: {other:?}"),
    }
    let watched = super::observe::watch_pipelines(&args, Some(&name), 500, false);
    let report = watched.and_then(|()| {
        let got = super::report::collect(&args, &name)?;
        let r = super::report::report_of(&name, &got)?;
        super::report::write(&r, &got.previews, &a.out)?;
        Ok(r)
    });
    stop.store(true, Ordering::Relaxed);
    let _ = supervisor.join();
    if let Ok(mut kids) = children.lock() {
        for c in kids.iter_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    service.close();
    let report = report?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.markdown());
        eprintln!("wrote {} and {}", a.out.join("report.md").display(), a.out.join("report.json").display());
    }
    Ok(())
}
