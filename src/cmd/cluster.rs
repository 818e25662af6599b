//! The cluster commands: `g2a coordinator`, `g2a worker`, `g2a submit`, `g2a status`,
//! `g2a watch`, `g2a logs`, `g2a cancel`, `g2a retry-failed`, `g2a workers`, and the
//! calls they share (`client_call`, `read_call`, `store_reader`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use protocol::msg::{self, Control, ControlReply, keys};
use protocol::{Capability, PipelineSpec};
use zenoh::Wait;

/// Where the cluster is.
#[derive(Debug, Args, Clone)]
pub struct ClusterArgs {
    /// Cluster name (the key-expression prefix).
    #[arg(long, default_value = "default", env = "G2A_CLUSTER")]
    pub cluster: String,
    /// Coordinator endpoint(s) to connect to.
    #[arg(long, default_value = "tcp/127.0.0.1:7447", env = "G2A_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// A Zenoh configuration file (TLS, user/password, access control).
    #[arg(long, env = "G2A_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Seconds to wait for the coordinator.
    #[arg(long, default_value_t = 5)]
    pub timeout: u64,
    /// The cluster token: calls that change the cluster and a worker's calls carry it, and
    /// so do reads from a coordinator that does not serve them openly.
    #[arg(long, env = "G2A_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

impl ClusterArgs {
    /// The token the calls carry (empty when none was given).
    pub fn token(&self) -> protocol::Token {
        protocol::Token::new(self.token.clone().unwrap_or_default())
    }
}

/// `g2a coordinator`.
#[derive(Debug, Args)]
pub struct CoordinatorArgs {
    /// Cluster name.
    #[arg(long, default_value = "default", env = "G2A_CLUSTER")]
    cluster: String,
    /// Endpoint(s) to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:7447", value_delimiter = ',')]
    listen: Vec<String>,
    /// Store folder (sled database and artifact blobs).
    #[arg(long, default_value = "out/coordinator")]
    store: PathBuf,
    /// The cluster token: lease requests, uploads and calls that change the cluster must
    /// carry it (at least 8 characters).
    #[arg(long, env = "G2A_TOKEN", hide_env_values = true)]
    token: String,
    /// Who may read (status, logs, artifacts): `open`, any caller that reaches the endpoint,
    /// or `token`, only callers with the cluster token. Default: open when every listen
    /// endpoint is on loopback, token otherwise.
    #[arg(long, value_enum)]
    reads: Option<Reads>,
    /// A Zenoh configuration file.
    #[arg(long, env = "G2A_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    /// Largest message taken, MiB (Zenoh drops bigger ones).
    #[arg(long, default_value_t = 64)]
    max_message_mib: u64,
    /// Largest artifact an upload may announce, MiB.
    #[arg(long, default_value_t = 65536)]
    max_artifact_mib: u64,
    /// Bytes all partial uploads may hold together, MiB.
    #[arg(long, default_value_t = 16384)]
    max_pending_upload_mib: u64,
    /// A partial upload untouched this long is removed, seconds.
    #[arg(long, default_value_t = 3600)]
    partial_upload_expiry_secs: u64,
    /// Lines of an attempt's log kept (the last ones).
    #[arg(long, default_value_t = 200)]
    max_log_lines: usize,
    /// Characters of one log line or status line kept.
    #[arg(long, default_value_t = 2000)]
    max_log_line_chars: usize,
    /// `artifacts gc` keeps every blob younger than this, referenced or not, seconds.
    #[arg(long, default_value_t = 600)]
    gc_min_age_secs: u64,
    /// HTTP address of `/metrics`, `/sd` and `/api/status` (`off` for none). Loopback
    /// unless told otherwise.
    #[arg(long, default_value = "127.0.0.1:9464")]
    http: String,
}

/// Who may read from a coordinator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Reads {
    /// Any caller that reaches an endpoint.
    Open,
    /// Only callers with the cluster token.
    Token,
}

/// `g2a worker`.
#[derive(Debug, Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Stable worker id (default: host name and process id).
    #[arg(long)]
    id: Option<String>,
    /// Capabilities, comma-separated: sim, render, train, policy, gpu, test.
    #[arg(long, value_delimiter = ',', default_value = "test")]
    caps: Vec<String>,
    /// Concurrent tasks.
    #[arg(long, default_value_t = 1)]
    slots: u32,
    /// Leases held ahead of the slots while the tasks are short (a median under 100 ms), so
    /// that a slot starts its next task without waiting for the coordinator; long tasks get
    /// none, so that a queued one never waits for a busy worker while another is free.
    #[arg(long, default_value_t = 16)]
    prefetch: u32,
    /// How long an idle worker waits before it asks for work again, milliseconds (it also
    /// asks at once when the coordinator says tasks became runnable).
    #[arg(long, default_value_t = 50)]
    poll_ms: u64,
    /// Threads each training task computes on (default: the host's cores divided among the
    /// slots; `g2a run` passes the cores divided among its workers).
    #[arg(long)]
    threads: Option<usize>,
    /// Zenoh link lease, milliseconds (how fast a stopped worker is noticed).
    #[arg(long, default_value_t = 1000)]
    link_lease_ms: u64,
    /// GPUs this worker offers.
    #[arg(long, default_value_t = 0)]
    gpus: u32,
    /// Folder of the download cache and working folders (default: out/worker/<id>).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// HTTP address of this worker's `/metrics` (`off` for none; port 0 picks a free one;
    /// the coordinator learns it and lists it for Prometheus service discovery).
    #[arg(long, default_value = "127.0.0.1:0")]
    metrics: String,
    /// Stop when the process that started this one exits, however it ended (`g2a run`
    /// starts its worker daemons so: killed, it leaves none behind working for nobody).
    #[arg(long)]
    exit_with_parent: bool,
}

/// `g2a submit`.
#[derive(Debug, Args)]
pub struct SubmitArgs {
    /// Pipeline TOML file.
    file: PathBuf,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Use each stage's `params.quick` overrides, as `g2a run --quick` does (without it they
    /// are dropped, so the tasks are those `g2a run` makes and their work is shared).
    #[arg(long)]
    quick: bool,
    /// Only these stages (comma-separated) and the stages their inputs come from, as
    /// `g2a run --stages`.
    #[arg(long, value_delimiter = ',', value_name = "STAGE,...")]
    stages: Vec<String>,
}

/// `g2a status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// One pipeline (default: all).
    pipeline: Option<String>,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Read this store folder, which no coordinator is serving, instead of asking the cluster.
    #[arg(long)]
    store: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `g2a cancel` and `g2a retry-failed`.
#[derive(Debug, Args)]
pub struct PipelineCallArgs {
    /// Pipeline name.
    pipeline: String,
    #[command(flatten)]
    cluster: ClusterArgs,
}

fn parse_caps(caps: &[String]) -> anyhow::Result<Vec<Capability>> {
    caps.iter()
        .map(|c| {
            serde_json::from_value::<Capability>(serde_json::Value::String(c.trim().to_string()))
                .map_err(|_| anyhow::anyhow!("unknown capability `{c}`; use sim, render, train, policy, gpu or test"))
        })
        .collect()
}

/// Runs the coordinator until interrupted.
pub fn coordinator(a: CoordinatorArgs) -> anyhow::Result<()> {
    if a.token.len() < 8 {
        bail!("the cluster token must have at least 8 characters");
    }
    let service = coordinator::service::Service::start(coordinator::service::ServiceConfig {
        cluster: a.cluster.clone(),
        listen: a.listen.clone(),
        connect: Vec::new(),
        store: a.store.clone(),
        open_reads: match a.reads {
            Some(r) => r == Reads::Open,
            None => coordinator::service::reads_open_by_default(&a.listen),
        },
        token: protocol::Token::new(a.token),
        zenoh_config: a.zenoh_config,
        tick_ms: 100,
        http: (a.http != "off").then(|| a.http.clone()),
        group_commit: true,
        scheduler: coordinator::Config::default(),
        store_faults: store_faults()?,
        check: submission_check()?,
        limits: coordinator::service::Limits {
            max_message_bytes: a.max_message_mib.saturating_mul(1 << 20),
            max_artifact_bytes: a.max_artifact_mib.saturating_mul(1 << 20),
            max_pending_upload_bytes: a.max_pending_upload_mib.saturating_mul(1 << 20),
            partial_upload_expiry_secs: a.partial_upload_expiry_secs,
            max_log_lines: a.max_log_lines,
            max_log_line_chars: a.max_log_line_chars,
            gc_min_age_secs: a.gc_min_age_secs,
        },
    })
    .with_context(|| format!("starting the coordinator with store {}", a.store.display()))?;
    announce(outln!(
        "coordinator of cluster `{}` listening on {} (store {})",
        a.cluster,
        a.listen.join(", "),
        a.store.display()
    ));
    if let Some(addr) = service.http_addr() {
        announce(outln!("http: http://{addr}/ (metrics at /metrics, worker discovery at /sd)"));
    }
    // Runs until the process is stopped, or until a store failure stops the service: the
    // process then exits, and whatever restarts it resumes from the store.
    loop {
        std::thread::sleep(Duration::from_millis(100));
        if let Some(why) = service.halted() {
            service.close();
            bail!("{} (store {})", coordinator::service::ServiceError::Halted(why), a.store.display());
        }
    }
}

/// The store failures `G2A_FAULT_STORE` asks for (`write:N`, `flush:N`): only in a build
/// with the `faults` feature, for the tests of fail-stop storage.
fn store_faults() -> anyhow::Result<coordinator::store::StoreFaults> {
    let Ok(plan) = std::env::var("G2A_FAULT_STORE") else { return Ok(Default::default()) };
    if !cfg!(feature = "faults") {
        bail!("G2A_FAULT_STORE is set, but this g2a was built without the `faults` feature: unset it");
    }
    plan.parse().map_err(|e: String| anyhow::anyhow!("G2A_FAULT_STORE: {e}"))
}

/// A daemon's start-up line that could not be written: said on standard error, and the daemon
/// goes on (its work does not depend on its output being read).
fn announce(written: anyhow::Result<()>) {
    if let Err(e) = written {
        tracing::warn!("{e:#}");
    }
}

fn wait_for_signal() {
    // The daemons run until the process is stopped; every transition is already durable,
    // so there is nothing to flush on the way out.
    loop {
        std::thread::sleep(Duration::from_secs(3600));
    }
}

/// Runs a worker until interrupted.
pub fn worker(a: WorkerArgs) -> anyhow::Result<()> {
    if a.exit_with_parent {
        // First: joining the cluster waits for its coordinator as long as it takes.
        exit_with_parent()?;
    }
    let caps = parse_caps(&a.caps)?;
    let token = a.cluster.token();
    if token.is_empty() {
        bail!("a worker needs the cluster's token: pass --token or set G2A_TOKEN, as for the coordinator");
    }
    let id = a.id.unwrap_or_else(|| {
        format!("{}-{}", std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into()), std::process::id())
    });
    let data_dir = a.data_dir.unwrap_or_else(|| PathBuf::from("out/worker").join(&id));
    let metrics = worker::WorkerMetrics::new();
    // Joining waits, without a word of its own, until a coordinator's endpoint answers.
    tracing::info!(
        worker = %id,
        "joining cluster `{}` via {} (waiting until its coordinator answers)",
        a.cluster.cluster,
        a.cluster.connect.join(", ")
    );
    let w = worker::Worker::start_with_metrics(
        worker::WorkerConfig {
            cluster: a.cluster.cluster.clone(),
            id: id.clone(),
            connect: a.cluster.connect.clone(),
            token,
            capabilities: caps.clone(),
            slots: a.slots,
            prefetch: a.prefetch,
            gpus: a.gpus,
            poll_ms: a.poll_ms,
            link_lease_ms: a.link_lease_ms,
            zenoh_config: a.cluster.zenoh_config.clone(),
            data_dir,
            metrics_http: (a.metrics != "off").then(|| a.metrics.clone()),
        },
        super::executors::for_capabilities(
            &caps,
            &metrics,
            a.threads.unwrap_or_else(|| trainer::train::threads_for(a.slots as usize)),
        )?,
        metrics,
    )?;
    announce(outln!("worker {id} joined cluster `{}` via {}", a.cluster.cluster, a.cluster.connect.join(", ")));
    if let Some(addr) = w.metrics_addr() {
        announce(outln!("metrics: http://{addr}/metrics"));
    }
    wait_for_signal();
    w.close();
    Ok(())
}

/// Ends this process soon after the process that started it is gone (its parent changes
/// when it is reparented). A task in hand is given up as a stopped worker's is: its lease
/// runs out and the coordinator gives it to another worker.
fn exit_with_parent() -> anyhow::Result<()> {
    let parent = std::os::unix::process::parent_id();
    std::thread::Builder::new()
        .name("g2a-parent-watch".into())
        .spawn(move || {
            loop {
                std::thread::sleep(Duration::from_millis(200));
                if std::os::unix::process::parent_id() != parent {
                    tracing::warn!("the process that started this worker (pid {parent}) has exited; stopping");
                    std::process::exit(1);
                }
            }
        })
        .context("starting the thread that watches the parent process")?;
    Ok(())
}

pub fn open_client(c: &ClusterArgs) -> anyhow::Result<zenoh::Session> {
    let zc = coordinator::service::zenoh_config(c.zenoh_config.as_ref(), "client", &[], &c.connect)?;
    zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// One call to the coordinator, failing with a clear message when none answers in time.
pub fn client_call(c: &ClusterArgs, call: &Control) -> anyhow::Result<ControlReply> {
    let unreachable = || {
        format!(
            "no coordinator of cluster `{}` answered within {} s at {}; is `g2a coordinator` running there?",
            c.cluster,
            c.timeout,
            c.connect.join(", ")
        )
    };
    let zc = coordinator::service::zenoh_config(c.zenoh_config.as_ref(), "client", &[], &c.connect)?;
    let session = zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}").context(unreachable()))?;
    let replies = session
        .get(keys::control(&c.cluster))
        .payload(msg::encode(&msg::ControlCall { token: c.token(), call: call.clone() }))
        .timeout(Duration::from_secs(c.timeout))
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let reply = replies.recv_timeout(Duration::from_secs(c.timeout)).ok().flatten();
    let _ = session.close().wait();
    let Some(reply) = reply else { bail!(unreachable()) };
    let sample = reply.result().map_err(|e| anyhow::anyhow!("the coordinator replied with an error: {e:?}"))?;
    Ok(msg::decode::<ControlReply>(&sample.payload().to_bytes())?)
}

pub fn expect_ok(r: ControlReply) -> anyhow::Result<()> {
    match r {
        ControlReply::Ok(m) => {
            outln!("{m}")?;
            Ok(())
        }
        ControlReply::Refused(m) => bail!("refused: {m}"),
        other => bail!("unexpected reply {other:?}"),
    }
}

/// `g2a submit`.
pub fn submit(a: SubmitArgs) -> anyhow::Result<()> {
    let spec = load_checked(&a.file, a.quick, &a.stages)?;
    expect_ok(client_call(&a.cluster, &Control::Submit { spec })?)
}

/// Refuses a pipeline whose stage parameters are wrong where that is known before it runs.
/// A pipeline file as `g2a run` and `g2a submit` send it: its `quick` tables applied or
/// dropped, cut to `stages` and what they read from (none: all), and its stages' parameters
/// checked.
pub fn load_checked(file: &std::path::Path, quick: bool, stages: &[String]) -> anyhow::Result<PipelineSpec> {
    let mut spec = PipelineSpec::load(file)?;
    spec.resolve_quick(quick).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    spec.keep_stages(stages).map_err(|e| anyhow::anyhow!("--stages: {e}"))?;
    check_stages(&spec, file)?;
    Ok(spec)
}

/// The checks `g2a submit` makes, for the coordinator to make of every submission.
pub fn submission_check() -> anyhow::Result<coordinator::service::SpecCheck> {
    let suite = sim_workers::Suite::builtin()?;
    Ok(coordinator::service::SpecCheck(std::sync::Arc::new(move |spec| crate::check::check_pipeline(spec, &suite))))
}

fn check_stages(spec: &PipelineSpec, file: &std::path::Path) -> anyhow::Result<()> {
    let problems = crate::check::check_pipeline(spec, &sim_workers::Suite::builtin()?);
    if !problems.is_empty() {
        bail!("{}: the pipeline was not submitted:\n  {}", file.display(), problems.join("\n  "));
    }
    Ok(())
}

/// `g2a cancel`.
pub fn cancel(a: PipelineCallArgs) -> anyhow::Result<()> {
    expect_ok(client_call(&a.cluster, &Control::Cancel { pipeline: a.pipeline })?)
}

/// `g2a retry-failed`.
pub fn retry_failed(a: PipelineCallArgs) -> anyhow::Result<()> {
    expect_ok(client_call(&a.cluster, &Control::RetryFailed { pipeline: a.pipeline })?)
}

/// `g2a status`.
pub fn status(a: StatusArgs) -> anyhow::Result<()> {
    let s = match read_call(
        &a.cluster,
        a.store.as_deref(),
        &Control::Status { pipeline: a.pipeline.clone(), counts_only: false },
    )? {
        ControlReply::Status(s) => s,
        ControlReply::Refused(m) => bail!("{m}"),
        _ => bail!("unexpected reply to a status call"),
    };
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&s)?)?;
        return Ok(());
    }
    if let Some(p) = &a.pipeline
        && s.pipelines.is_empty()
    {
        bail!("no pipeline named `{p}`");
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header([
        "pipeline",
        "rev",
        "completed",
        "leased",
        "ready",
        "blocked",
        "failed",
        "cancelled",
        "waiting",
    ]);
    for p in &s.pipelines {
        let n = |k: &str| p.counts.get(k).copied().unwrap_or(0).to_string();
        t.add_row([
            p.name.clone(),
            p.revision.to_string(),
            n("completed"),
            n("leased"),
            n("ready"),
            n("blocked"),
            n("failed"),
            n("cancelled"),
            p.waiting.join("; "),
        ]);
    }
    outln!("{t}")?;
    // One pipeline named: its tasks too, by the names `g2a logs` takes.
    if let (Some(_), [p]) = (&a.pipeline, s.pipelines.as_slice()) {
        let mut t = Table::new();
        t.load_preset(UTF8_FULL_CONDENSED)
            .set_header(["task", "state", "attempt", "worker", "progress", "ran", "error"]);
        let now_ms = coordinator::service::now_ms();
        for task in &p.tasks {
            let state = if task.cached { format!("{} (cache)", task.state) } else { task.state.clone() };
            let error = task.error.as_deref().unwrap_or("");
            // The first line of an error, at most 80 characters: `g2a logs` has the rest.
            let first: String = error.lines().next().unwrap_or("").chars().take(80).collect();
            t.add_row([
                task.task.to_string(),
                state,
                task.attempt.to_string(),
                task.worker.clone().unwrap_or_else(|| "-".into()),
                task.progress.map_or_else(|| "-".into(), |x| format!("{:.0}%", x * 100.0)),
                task.ran_ms(now_ms).map_or_else(|| "-".into(), |ms| super::clock(std::time::Duration::from_millis(ms))),
                first,
            ]);
        }
        outln!("{t}")?;
    }
    outln!("workers: {}", if s.workers.is_empty() { "none".to_string() } else { s.workers.join(", ") })?;
    Ok(())
}

/// `g2a workers`.
#[derive(Debug, Args)]
pub struct WorkersArgs {
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `g2a workers`.
pub fn workers(a: WorkersArgs) -> anyhow::Result<()> {
    let ControlReply::Workers(list) = client_call(&a.cluster, &Control::Workers)? else { bail!("unexpected reply") };
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&list)?)?;
        return Ok(());
    }
    let mut t = Table::new();
    // A worker whose announcement the coordinator could not read gets a column saying why.
    let problems = list.iter().any(|w| w.problem.is_some());
    let mut header = vec!["worker", "capabilities", "slots", "leases", "gpus", "kinds", "metrics", "version"];
    if problems {
        header.push("problem");
    }
    t.load_preset(UTF8_FULL_CONDENSED).set_header(header);
    for w in &list {
        let caps: Vec<String> = w
            .info
            .capabilities
            .iter()
            .map(|c| serde_json::to_value(c).map(|v| v.to_string()).unwrap_or_default())
            .collect();
        let mut row = vec![
            w.info.worker.clone(),
            caps.join(",").replace('"', ""),
            w.info.slots.to_string(),
            w.leases.to_string(),
            w.info.gpus.to_string(),
            w.info.kinds.join(","),
            w.info.metrics_addr.clone().unwrap_or_else(|| "-".into()),
            w.info.version.clone(),
        ];
        if problems {
            row.push(w.problem.clone().unwrap_or_else(|| "-".into()));
        }
        t.add_row(row);
    }
    outln!("{t}")?;
    Ok(())
}

/// A store folder that no coordinator is serving, opened to read.
pub fn store_reader(store: &std::path::Path) -> anyhow::Result<coordinator::service::StoreReader> {
    // Opening creates a database where there is none: refuse a folder that is not a store.
    if !store.join("db").is_dir() {
        bail!(
            "{} is not a coordinator store (it has no `db` folder): pass the coordinator's `--store`, \
             or DIR/store after `g2a run --out DIR`",
            store.display()
        );
    }
    coordinator::service::StoreReader::open(store).map_err(|e| {
        // sled's own lock error names the file; say what holds it and what to do instead.
        let hint = if e.to_string().contains("could not acquire lock") {
            " (a coordinator, or another reader, holds its lock: stop it, or ask the running cluster \
             with the same command without --store)"
        } else {
            ""
        };
        anyhow::anyhow!(e).context(format!("opening the store {}{hint}", store.display()))
    })
}

/// A read-only call answered by the store folder `store` when given, else by the cluster.
pub fn read_call(
    cluster: &ClusterArgs,
    store: Option<&std::path::Path>,
    call: &Control,
) -> anyhow::Result<ControlReply> {
    match store {
        Some(dir) => Ok(store_reader(dir)?.call(call)),
        None => client_call(cluster, call),
    }
}
