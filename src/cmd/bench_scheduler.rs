//! `g2a bench scheduler`: no-op task throughput and lease round trips with 1, 4 and 16
//! workers, and artifact transfer rates, on an in-process coordinator over loopback Zenoh;
//! its workers are in-process loops, and with `--daemons` also worker daemon processes.

use std::time::{Duration, Instant};

use protocol::msg::{self, Control, ControlReply, LeaseRequest, keys};

use zenoh::Wait;

use super::cluster::{ClusterArgs, client_call};

/// The benchmark cluster's token.
const TOKEN: &str = "bench-token";

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len().saturating_sub(1)) as f64 * q).round() as usize).copied().unwrap_or(f64::NAN)
}

/// Figures of one worker count.
#[derive(Debug, serde::Serialize)]
pub struct Row {
    /// Whether the coordinator flushed with group commit.
    pub group_commit: bool,
    /// Workers.
    pub workers: usize,
    /// Whether they were worker daemon processes (`g2a worker`, one slot each) rather than
    /// loops in this process.
    pub daemons: bool,
    /// Leases each worker held ahead of its slot.
    pub prefetch: u32,
    /// No-op tasks.
    pub tasks: u32,
    /// Completed tasks per second.
    pub tasks_per_sec: f64,
    /// Lease round trip (NoWork) during the run, median, microseconds.
    pub lease_rtt_p50_us: f64,
    /// 99th percentile.
    pub lease_rtt_p99_us: f64,
}

/// Runs the benchmark.
/// Median latency of a 4 KiB write plus `fdatasync` in `dir`, microseconds: what one
/// durable commit costs on this disk at the moment of the run.
pub fn fsync_p50_us(dir: &std::path::Path) -> anyhow::Result<f64> {
    use std::io::Write;
    let mut f = std::fs::File::create(dir.join("fsync-probe"))?;
    let mut v = Vec::new();
    for _ in 0..50 {
        let t = Instant::now();
        f.write_all(&[7u8; 4096])?;
        f.sync_data()?;
        v.push(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok(quantile(&mut v, 0.5))
}

/// How long a task waited for another worker after its worker was stopped, milliseconds
/// from the signal to the new lease, one figure a repeat.
#[derive(Debug, Default, serde::Serialize)]
pub struct Failover {
    /// After SIGKILL: the worker's liveliness token vanishes with its connection.
    pub killed_ms: Vec<f64>,
    /// After SIGSTOP: the token vanishes when the worker's Zenoh link lease (1 s) runs out.
    pub frozen_ms: Vec<f64>,
}

/// What one [`run`] measured.
#[derive(Debug)]
pub struct Figures {
    /// Throughput and round trips, a row per worker count and layout.
    pub rows: Vec<Row>,
    /// Artifact upload and download, MB/s (NaN when not measured).
    pub up: f64,
    /// See `up`.
    pub down: f64,
    /// Failover times (empty when not measured).
    pub failover: Failover,
}

/// Runs the benchmark: every worker count (as in-process loops, then as daemons too when
/// `daemons`), then a `blob_mib` transfer (none for 0), then `failover` repeats of the
/// failover measurement (none for 0).
pub fn run(
    tasks: u32,
    worker_counts: &[usize],
    blob_mib: usize,
    group_commit: bool,
    daemons: bool,
    prefetch: u32,
    failover: usize,
) -> anyhow::Result<Figures> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let store = tempfile::tempdir()?;
    let cluster = format!("bench-{}", std::process::id());
    let token = protocol::Token::new(TOKEN);
    let service = coordinator::service::Service::start(coordinator::service::ServiceConfig {
        cluster: cluster.clone(),
        listen: vec![endpoint.clone()],
        connect: Vec::new(),
        store: store.path().to_path_buf(),
        token: token.clone(),
        open_reads: true,
        zenoh_config: None,
        tick_ms: 100,
        http: None,
        group_commit,
        scheduler: coordinator::Config::default(),
        store_faults: Default::default(),
        check: super::cluster::submission_check()?,
        limits: coordinator::service::Limits::default(),
    })?;
    let data = tempfile::tempdir()?;
    let args = ClusterArgs {
        cluster: cluster.clone(),
        connect: vec![endpoint.clone()],
        zenoh_config: None,
        timeout: 10,
        token: Some(TOKEN.into()),
    };
    let zc = coordinator::service::zenoh_config(None, "client", &[], &args.connect)?;
    let probe = zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let bench = Bench { cluster, endpoint, token, args, probe, data: data.path().to_path_buf(), prefetch };
    let mut rows = Vec::new();
    for (run, &n) in worker_counts.iter().enumerate() {
        let workers = bench.workers(run, n)?;
        rows.push(bench.pipeline(run, n, tasks, group_commit, false)?);
        for w in workers {
            w.close();
        }
        if daemons {
            let run = run + worker_counts.len();
            let daemons = bench.daemons(run, n)?;
            let row = bench.pipeline(run, n, tasks, group_commit, true);
            drop(daemons);
            rows.push(row?);
        }
    }
    let (up, down) = if blob_mib == 0 { (f64::NAN, f64::NAN) } else { bench.transfer(blob_mib)? };
    let mut times = Failover::default();
    for i in 0..failover {
        // Runs of their own, after the throughput runs' (as in-process loops, then as daemons).
        let run = 2 * (worker_counts.len() + i);
        times.killed_ms.push(bench.failover(run, false)?);
        times.frozen_ms.push(bench.failover(run + 1, true)?);
    }
    let _ = bench.probe.close().wait();
    service.close();
    Ok(Figures { rows, up, down, failover: times })
}

/// Worker daemon processes and their ids, killed when dropped.
struct Daemons {
    children: Vec<std::process::Child>,
    ids: Vec<String>,
}

impl Drop for Daemons {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A benchmark's cluster: its coordinator's address and token, and a probe session.
struct Bench {
    cluster: String,
    endpoint: String,
    token: protocol::Token,
    args: ClusterArgs,
    probe: zenoh::Session,
    data: std::path::PathBuf,
    /// Leases each worker holds ahead of its slot.
    prefetch: u32,
}

impl Bench {
    /// `n` workers of the test kinds, one slot each, named for run `run`.
    fn workers(&self, run: usize, n: usize) -> anyhow::Result<Vec<worker::Worker>> {
        (0..n)
            .map(|i| {
                worker::Worker::start(
                    worker::WorkerConfig {
                        cluster: self.cluster.clone(),
                        id: format!("bench-{run}-{i}"),
                        connect: vec![self.endpoint.clone()],
                        token: self.token.clone(),
                        capabilities: vec![protocol::Capability::Test],
                        slots: 1,
                        prefetch: self.prefetch,
                        gpus: 0,
                        poll_ms: 5,
                        link_lease_ms: 1000,
                        zenoh_config: None,
                        data_dir: self.data.join(format!("w{run}-{i}")),
                        metrics_http: None,
                    },
                    {
                        let mut r = worker::Registry::new();
                        r.add_all(worker::testing::test_executors())?;
                        r
                    },
                )
                .map_err(|e| anyhow::anyhow!("{e}"))
            })
            .collect()
    }

    /// `n` worker daemons (this executable's `g2a worker`, the test kinds, one slot each),
    /// named for run `run`; returns once the coordinator lists every one of them.
    fn daemons(&self, run: usize, n: usize) -> anyhow::Result<Daemons> {
        let exe = std::env::current_exe()?;
        let ids: Vec<String> = (0..n).map(|i| format!("bench-{run}-{i}")).collect();
        let mut daemons = Daemons { children: Vec::new(), ids: ids.clone() };
        for id in &ids {
            let child =
                super::run::worker_daemon(&exe, &self.cluster, &self.endpoint, TOKEN, id, "test", &self.data.join(id))
                    .args(["--metrics", "off", "--prefetch", &self.prefetch.to_string()])
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .map_err(|e| anyhow::anyhow!("starting a worker daemon ({}): {e}", exe.display()))?;
            daemons.children.push(child);
        }
        let start = Instant::now();
        loop {
            if let ControlReply::Workers(list) = client_call(&self.args, &Control::Workers)?
                && ids.iter().all(|id| list.iter().any(|w| &w.info.worker == id))
            {
                return Ok(daemons);
            }
            anyhow::ensure!(start.elapsed() < Duration::from_secs(60), "the worker daemons did not join within 60 s");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Run `run`: a pipeline of `tasks` no-op tasks on the `workers` started for it, timed,
    /// with lease round trips probed while it runs.
    fn pipeline(
        &self,
        run: usize,
        workers: usize,
        tasks: u32,
        group_commit: bool,
        daemons: bool,
    ) -> anyhow::Result<Row> {
        let (args, cluster) = (&self.args, &self.cluster);
        let name = format!("noop{run}{}", if group_commit { "g" } else { "s" });
        // The run number in the params keeps runs from being served from each other's cache.
        let spec = protocol::PipelineSpec::parse(
            &format!(
                "name = \"{name}\"\n[[stages]]\nname = \"a\"\nkind = \"echo\"\nshards = {tasks}\nrequires = [\"test\"]\n[stages.params]\nsalt = {run}\n"
            ),
            "bench",
        )?;
        let start = Instant::now();
        match client_call(args, &Control::Submit { spec })? {
            ControlReply::Ok(_) => {}
            other => anyhow::bail!("submit refused: {other:?}"),
        }
        // Probe lease round trips while the workers run (the probe can run nothing), every 5 ms.
        let mut rtts = Vec::new();
        let req = msg::encode(&LeaseRequest {
            worker: "probe".into(),
            capabilities: vec![],
            slots: 1,
            token: self.token.clone(),
            ..Default::default()
        });
        loop {
            for _ in 0..20 {
                let t = Instant::now();
                let replies =
                    self.probe.get(keys::lease(cluster)).payload(req.clone()).timeout(Duration::from_secs(5)).wait();
                if let Ok(r) = replies
                    && r.recv().is_ok()
                {
                    rtts.push(t.elapsed().as_secs_f64() * 1e6);
                }
                // Paced, so that the probe samples the round trip without loading the
                // coordinator the way a 17th worker in a tight loop would.
                std::thread::sleep(Duration::from_millis(5));
            }
            let ControlReply::Status(s) =
                client_call(args, &Control::Status { pipeline: Some(name.clone()), counts_only: true })?
            else {
                anyhow::bail!("no status")
            };
            let done = s.pipelines.first().and_then(|p| p.counts.get("completed")).copied().unwrap_or(0);
            if done as u32 >= tasks {
                break;
            }
            anyhow::ensure!(start.elapsed() < Duration::from_secs(600), "the benchmark pipeline did not finish");
        }
        let secs = start.elapsed().as_secs_f64();
        Ok(Row {
            group_commit,
            workers,
            daemons,
            prefetch: self.prefetch,
            tasks,
            tasks_per_sec: f64::from(tasks) / secs,
            lease_rtt_p50_us: quantile(&mut rtts, 0.5),
            lease_rtt_p99_us: quantile(&mut rtts, 0.99),
        })
    }

    /// Run `run` of the failover measurement: two worker daemons, one long task; once one of
    /// them holds its lease, that one is killed (SIGKILL), or frozen (SIGSTOP) with `freeze`;
    /// returns the milliseconds from the signal to the other's lease, as the task's log
    /// records it (the coordinator's clock, which is this process's).
    fn failover(&self, run: usize, freeze: bool) -> anyhow::Result<f64> {
        let name = format!("failover{run}{}", if freeze { "f" } else { "k" });
        let mut daemons = self.daemons(run, 2)?;
        // The lease outlives the measurement: only the worker's liveliness ends it.
        let spec = protocol::PipelineSpec::parse(
            &format!(
                "name = \"{name}\"\n[[stages]]\nname = \"a\"\nkind = \"sleep\"\nrequires = [\"test\"]\nheartbeat_timeout_ms = 60000\nretries = 2\n[stages.params]\nms = 600000\n"
            ),
            "bench",
        )?;
        match client_call(&self.args, &Control::Submit { spec })? {
            ControlReply::Ok(_) => {}
            other => anyhow::bail!("submit refused: {other:?}"),
        }
        let task = protocol::TaskId { pipeline: name.clone(), revision: 1, stage: "a".into(), shard: 0 };
        let leased_by = |log: &protocol::msg::TaskLog| -> Vec<(String, u64)> {
            log.events
                .iter()
                .filter_map(|e| Some((e.text.strip_prefix("leased by ")?.split(',').next()?.to_string(), e.at_ms)))
                .collect()
        };
        let logs = || -> anyhow::Result<protocol::msg::TaskLog> {
            match client_call(&self.args, &Control::Logs { task: task.clone() })? {
                ControlReply::Logs(l) => Ok(l),
                other => anyhow::bail!("no log of {task}: {other:?}"),
            }
        };
        let start = Instant::now();
        let first = loop {
            if let Some((w, _)) = leased_by(&logs()?).into_iter().next() {
                break w;
            }
            anyhow::ensure!(start.elapsed() < Duration::from_secs(30), "the failover task was never leased");
            std::thread::sleep(Duration::from_millis(5));
        };
        let holder =
            daemons.ids.iter().position(|id| *id == first).ok_or_else(|| anyhow::anyhow!("leased by {first}"))?;
        let at = coordinator::service::now_ms();
        if freeze {
            let pid = daemons.children[holder].id().to_string();
            anyhow::ensure!(std::process::Command::new("kill").args(["-STOP", &pid]).status()?.success(), "kill -STOP");
        } else {
            daemons.children[holder].kill()?;
        }
        let again = loop {
            if let Some((_, ms)) = leased_by(&logs()?).into_iter().find(|(w, _)| *w != first) {
                break ms;
            }
            anyhow::ensure!(start.elapsed() < Duration::from_secs(60), "the failover task was never leased again");
            std::thread::sleep(Duration::from_millis(5));
        };
        if freeze {
            let pid = daemons.children[holder].id().to_string();
            let _ = std::process::Command::new("kill").args(["-CONT", &pid]).status();
        }
        let _ = client_call(&self.args, &Control::Cancel { pipeline: name });
        drop(daemons);
        Ok(again.saturating_sub(at) as f64)
    }

    /// Artifact transfer: one blob of `mib` MiB up and back down, in chunks, as workers move
    /// them; MB/s each way.
    fn transfer(&self, mib: usize) -> anyhow::Result<(f64, f64)> {
        let (probe, cluster) = (&self.probe, &self.cluster);
        let blob: Vec<u8> = (0..mib << 20).map(|i| (i as u32).wrapping_mul(2_654_435_761) as u8).collect();
        let file = self.data.join("blob.bin");
        std::fs::write(&file, &blob)?;
        drop(blob);
        let t = Instant::now();
        let grant = msg::UploadGrant::Token(self.token.clone());
        let (id, _) = worker::transfer::upload(probe, cluster, &file, "bench", &grant)?;
        let up = (mib << 20) as f64 / 1e6 / t.elapsed().as_secs_f64();
        let cache = blobstore::BlobStore::open(&self.data.join("cache"))?;
        let t = Instant::now();
        let got = worker::transfer::download(probe, cluster, &id, &cache, &self.token)?;
        let down = (mib << 20) as f64 / 1e6 / t.elapsed().as_secs_f64();
        anyhow::ensure!(got.bytes == (mib << 20) as u64 && !got.hit, "blob download moved {} bytes", got.bytes);
        Ok((up, down))
    }
}
