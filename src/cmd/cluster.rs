//! The cluster commands: `g2a coordinator`, `g2a worker`, `g2a submit`, `g2a status`,
//! `g2a cancel`, `g2a retry-failed`.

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
    /// Cluster token for mutating calls.
    #[arg(long, env = "G2A_TOKEN", hide_env_values = true)]
    token: String,
    /// A Zenoh configuration file.
    #[arg(long, env = "G2A_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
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
    /// Zenoh link lease, milliseconds (how fast a stopped worker is noticed).
    #[arg(long, default_value_t = 1000)]
    link_lease_ms: u64,
}

/// `g2a submit`.
#[derive(Debug, Args)]
pub struct SubmitArgs {
    /// Pipeline TOML file.
    file: PathBuf,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Cluster token.
    #[arg(long, env = "G2A_TOKEN", hide_env_values = true)]
    token: String,
}

/// `g2a status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// One pipeline (default: all).
    pipeline: Option<String>,
    #[command(flatten)]
    cluster: ClusterArgs,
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
    /// Cluster token.
    #[arg(long, env = "G2A_TOKEN", hide_env_values = true)]
    token: String,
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
        token: a.token,
        zenoh_config: a.zenoh_config,
        tick_ms: 100,
        scheduler: coordinator::Config::default(),
    })
    .with_context(|| format!("starting the coordinator with store {}", a.store.display()))?;
    println!(
        "coordinator of cluster `{}` listening on {} (store {})",
        a.cluster,
        a.listen.join(", "),
        a.store.display()
    );
    wait_for_signal();
    service.close();
    Ok(())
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
    let caps = parse_caps(&a.caps)?;
    let id = a.id.unwrap_or_else(|| {
        format!("{}-{}", std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into()), std::process::id())
    });
    let w = worker::Worker::start(
        worker::WorkerConfig {
            cluster: a.cluster.cluster.clone(),
            id: id.clone(),
            connect: a.cluster.connect.clone(),
            capabilities: caps,
            slots: a.slots,
            poll_ms: 50,
            link_lease_ms: a.link_lease_ms,
            zenoh_config: a.cluster.zenoh_config.clone(),
        },
        worker::executors::test_executors(),
    )?;
    println!("worker {id} joined cluster `{}` via {}", a.cluster.cluster, a.cluster.connect.join(", "));
    wait_for_signal();
    w.close();
    Ok(())
}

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
        .payload(msg::encode(call))
        .timeout(Duration::from_secs(c.timeout))
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let reply = replies.recv_timeout(Duration::from_secs(c.timeout)).ok().flatten();
    let _ = session.close().wait();
    let Some(reply) = reply else { bail!(unreachable()) };
    let sample = reply.result().map_err(|e| anyhow::anyhow!("the coordinator replied with an error: {e:?}"))?;
    Ok(msg::decode::<ControlReply>(&sample.payload().to_bytes())?)
}

fn expect_ok(r: ControlReply) -> anyhow::Result<()> {
    match r {
        ControlReply::Ok(m) => {
            println!("{m}");
            Ok(())
        }
        ControlReply::Refused(m) => bail!("refused: {m}"),
        other => bail!("unexpected reply {other:?}"),
    }
}

/// `g2a submit`.
pub fn submit(a: SubmitArgs) -> anyhow::Result<()> {
    let spec = PipelineSpec::load(&a.file)?;
    expect_ok(client_call(&a.cluster, &Control::Submit { token: a.token, spec })?)
}

/// `g2a cancel`.
pub fn cancel(a: PipelineCallArgs) -> anyhow::Result<()> {
    expect_ok(client_call(&a.cluster, &Control::Cancel { token: a.token, pipeline: a.pipeline })?)
}

/// `g2a retry-failed`.
pub fn retry_failed(a: PipelineCallArgs) -> anyhow::Result<()> {
    expect_ok(client_call(&a.cluster, &Control::RetryFailed { token: a.token, pipeline: a.pipeline })?)
}

/// `g2a status`.
pub fn status(a: StatusArgs) -> anyhow::Result<()> {
    let ControlReply::Status(s) = client_call(&a.cluster, &Control::Status { pipeline: a.pipeline.clone() })? else {
        bail!("unexpected reply to a status call")
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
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
    println!("{t}");
    println!("workers: {}", if s.workers.is_empty() { "none".to_string() } else { s.workers.join(", ") });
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
        let rows: Vec<_> = list.iter().map(|(w, n)| serde_json::json!({"worker": w, "leases": n})).collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(["worker", "leases"]);
    for (w, n) in &list {
        t.add_row([w.clone(), n.to_string()]);
    }
    println!("{t}");
    Ok(())
}

/// `g2a artifacts ...`.
#[derive(Debug, clap::Subcommand)]
pub enum ArtifactsCommand {
    /// List stored artifacts.
    Ls {
        #[command(flatten)]
        cluster: ClusterArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Download one artifact (checked against its id).
    Get {
        /// Artifact id (64 hex digits).
        id: String,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cluster: ClusterArgs,
    },
    /// Remove the artifacts nothing references.
    Gc {
        #[command(flatten)]
        cluster: ClusterArgs,
        /// Cluster token.
        #[arg(long, env = "G2A_TOKEN", hide_env_values = true)]
        token: String,
    },
}

/// Runs `g2a artifacts ...`.
pub fn artifacts(cmd: ArtifactsCommand) -> anyhow::Result<()> {
    match cmd {
        ArtifactsCommand::Ls { cluster, json } => {
            let ControlReply::Artifacts(list) = client_call(&cluster, &Control::Artifacts)? else {
                bail!("unexpected reply")
            };
            if json {
                let rows: Vec<_> = list.iter().map(|(id, n)| serde_json::json!({"id": id, "size_bytes": n})).collect();
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                for (id, n) in &list {
                    println!("{id}  {n:>12} bytes");
                }
                println!("{} artifacts", list.len());
            }
            Ok(())
        }
        ArtifactsCommand::Get { id, out, cluster } => {
            let id = protocol::ArtifactId::try_from(id).map_err(|e| anyhow::anyhow!(e))?;
            let zc =
                coordinator::service::zenoh_config(cluster.zenoh_config.as_ref(), "client", &[], &cluster.connect)?;
            let session = zenoh::open(zc).wait().map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            let replies = session
                .get(keys::blob_get(&cluster.cluster))
                .payload(msg::encode(&id))
                .timeout(Duration::from_secs(cluster.timeout.max(30)))
                .wait()
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            let bytes = replies
                .recv_timeout(Duration::from_secs(cluster.timeout.max(30)))
                .ok()
                .flatten()
                .and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().into_owned()));
            let _ = session.close().wait();
            let Some(bytes) = bytes else { bail!("no coordinator answered at {}", cluster.connect.join(", ")) };
            if protocol::ArtifactId::of(&bytes) != id {
                bail!("artifact {id} is not available: {}", String::from_utf8_lossy(&bytes[..bytes.len().min(200)]));
            }
            sim_workers::preview::write_atomic(&out, &bytes)?;
            println!("wrote {} ({} bytes)", out.display(), bytes.len());
            Ok(())
        }
        ArtifactsCommand::Gc { cluster, token } => expect_ok(client_call(&cluster, &Control::ArtifactGc { token })?),
    }
}
