//! The test cluster: a real coordinator and worker processes on loopback, free ports,
//! multicast scouting off; shared by the end-to-end tests.
#![allow(dead_code)]

pub mod net;

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub const TOKEN: &str = "test-token-123";

/// A small pipeline through every kind the fleet runs: 2 robot demos of `push_block`, their
/// human videos and tracks, the dataset, a 6-step `gen2act` training run, and a one-episode
/// evaluation on MG (5 tasks). `name` is the pipeline's name.
pub fn small_pipeline(name: &str) -> String {
    SMALL_PIPELINE.replace("NAME", name)
}

const SMALL_PIPELINE: &str = r#"
name = "NAME"
[[stages]]
name = "robot"
kind = "collect"
requires = ["sim", "render"]
[stages.params]
split = "train"
tasks = ["push_block"]
episodes = 2
size = 64
[[stages]]
name = "generate"
kind = "generate"
inputs = ["robot"]
requires = ["sim", "render"]
[stages.params]
frames = 8
queries = 16
[[stages]]
name = "dataset"
kind = "dataset"
inputs = ["generate"]
[[stages]]
name = "gen2act"
kind = "train"
inputs = ["dataset"]
requires = ["train"]
[stages.params]
steps = 6
batch = 2
checkpoint_every = 3
[[stages]]
name = "eval"
kind = "eval"
inputs = ["gen2act"]
requires = ["sim", "render"]
[stages.params]
levels = ["MG"]
tasks = ["push_block"]
episodes = 1
size = 64
frames = 8
"#;

/// A pipeline of `shards` `sleep` tasks of `ms` each (heartbeat deadline 2 s), then one
/// `echo` task that reads all their outputs.
pub fn work_then_reduce(name: &str, shards: u32, ms: u64) -> String {
    format!(
        "name = \"{name}\"\n[[stages]]\nname = \"work\"\nkind = \"sleep\"\nshards = {shards}\nrequires = [\"test\"]\n\
         heartbeat_timeout_ms = 2000\n[stages.params]\nms = {ms}\n[[stages]]\nname = \"reduce\"\nkind = \"echo\"\n\
         inputs = [\"work\"]\nrequires = [\"test\"]\n"
    )
}

/// A port free now, below the kernel's ephemeral range (32768 and up here): a port the
/// kernel hands out for port 0 (another test's `free_port` of old, any outgoing connection)
/// can never be one of these, so a coordinator restarted on its port finds it free again.
pub fn free_port() -> u16 {
    use std::hash::{BuildHasher, Hasher};
    loop {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u32(std::process::id());
        let port = 20_000 + (h.finish() % 12_000) as u16;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
}

pub struct Cluster {
    pub endpoint: String,
    pub http_port: u16,
    pub cluster: String,
    pub store: tempfile::TempDir,
    pub coordinator: Option<Child>,
    pub workers: Vec<Child>,
    /// Arguments the coordinator starts with besides its cluster, endpoints, token and store.
    pub coordinator_args: Vec<String>,
    /// Environment variables the coordinator starts with (a fault to inject, say).
    pub coordinator_env: Vec<(String, String)>,
    /// Where the coordinator keeps its store, when not in [`Cluster::store`].
    pub coordinator_store: Option<std::path::PathBuf>,
    /// The token [`Cluster::g2a`] calls carry (in `G2A_TOKEN`), none by default: reads on
    /// loopback need none, and a call that changes the cluster passes `--token`.
    pub client_token: Option<String>,
    /// The hosts (network namespaces) this cluster runs on, when not all on this one: the
    /// coordinator and the CLI calls on [`Cluster::coordinator_host`], each worker where
    /// [`Cluster::add_worker_on`] puts it.
    pub hosts: Option<Arc<net::Hosts>>,
    pub coordinator_host: Option<String>,
}

impl Cluster {
    /// A cluster whose coordinator answers. A port [`free_port`] found free can be taken by
    /// another test's process before the coordinator binds it; a coordinator that exits
    /// saying so is started again on other ports.
    pub fn new(name: &str) -> Self {
        Self::with_coordinator_args(name, &[])
    }

    /// A cluster whose coordinator starts with `args` too; with `--reads token`, this
    /// harness's own calls carry the token.
    pub fn with_coordinator_args(name: &str, args: &[&str]) -> Self {
        Self::configured(name, args, &[], None)
    }

    /// A cluster whose coordinator starts with `args` and the environment `env`, its store
    /// in `store` (a folder of its own, a small file system say) or else in [`Cluster::store`].
    pub fn configured(name: &str, args: &[&str], env: &[(&str, &str)], store: Option<std::path::PathBuf>) -> Self {
        Self::placed(name, args, env, store, None)
    }

    /// A cluster on `hosts` (network namespaces of [`net::Hosts`]): the coordinator on the
    /// first, listening on its address there, and the calls of [`Cluster::g2a`] made from
    /// it (with the token: a coordinator off loopback serves no reads without one). Workers
    /// go where [`Cluster::add_worker_on`] puts them.
    pub fn on_hosts(name: &str, hosts: &[&str], args: &[&str]) -> Self {
        let net = Arc::new(net::Hosts::new(hosts));
        Self::placed(name, args, &[], None, Some((net, hosts[0].to_string())))
    }

    fn placed(
        name: &str,
        args: &[&str],
        env: &[(&str, &str)],
        store: Option<std::path::PathBuf>,
        hosts: Option<(Arc<net::Hosts>, String)>,
    ) -> Self {
        let mut attempt = 0;
        let listen_on = hosts.as_ref().map_or("127.0.0.1".to_string(), |(h, first)| h.addr(first));
        loop {
            attempt += 1;
            let mut c = Cluster {
                endpoint: format!("tcp/{listen_on}:{}", free_port()),
                http_port: free_port(),
                cluster: format!("{name}-{}", std::process::id()),
                store: tempfile::tempdir().expect("store"),
                coordinator: None,
                workers: Vec::new(),
                coordinator_args: args.iter().map(|a| a.to_string()).collect(),
                coordinator_env: env.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
                coordinator_store: store.clone(),
                client_token: (hosts.is_some() || args.windows(2).any(|w| w == ["--reads", "token"]))
                    .then(|| TOKEN.to_string()),
                hosts: hosts.as_ref().map(|(h, _)| h.clone()),
                coordinator_host: hosts.as_ref().map(|(_, first)| first.clone()),
            };
            match c.try_start_coordinator() {
                Ok(()) => return c,
                Err(why) if why.contains("Address already in use") && attempt < 3 => {
                    eprintln!("attempt {attempt}: {why}; trying other ports");
                }
                Err(why) => panic!("the coordinator did not come up: {why}"),
            }
        }
    }

    /// Starts the coordinator on this cluster's ports and store (again, after
    /// [`Cluster::kill_coordinator`]).
    pub fn start_coordinator(&mut self) {
        if let Err(why) = self.try_start_coordinator() {
            panic!("the coordinator did not come up: {why}");
        }
    }

    /// Starts the coordinator and waits until it answers a status call; its standard error
    /// goes to `coordinator.log` in the store folder and comes back in the error.
    fn try_start_coordinator(&mut self) -> Result<(), String> {
        let log_path = self.store.path().join("coordinator.log");
        let log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path).expect("coordinator.log");
        let mut child = self
            .command(self.coordinator_host.as_deref())
            .args(["coordinator", "--cluster", &self.cluster, "--listen", &self.endpoint, "--token", TOKEN])
            .args(["--http", &format!("127.0.0.1:{}", self.http_port), "--store"])
            .arg(self.coordinator_store.as_deref().unwrap_or(self.store.path()))
            .args(&self.coordinator_args)
            .envs(self.coordinator_env.iter().map(|(k, v)| (k, v)))
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("coordinator");
        let log = || std::fs::read_to_string(&log_path).unwrap_or_default();
        let t = Instant::now();
        while self.status().is_none() {
            if let Ok(Some(exit)) = child.try_wait() {
                return Err(format!("it exited ({exit}):\n{}", log()));
            }
            if t.elapsed() > Duration::from_secs(20) {
                self.coordinator = Some(child);
                return Err(format!("it did not answer within 20 s; its log:\n{}", log()));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        self.coordinator = Some(child);
        Ok(())
    }

    pub fn kill_coordinator(&mut self) {
        if let Some(mut c) = self.coordinator.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    pub fn add_worker(&mut self, id: &str, caps: &str) -> usize {
        self.add_worker_with(id, caps, 2)
    }

    pub fn add_worker_with(&mut self, id: &str, caps: &str, slots: u32) -> usize {
        self.add_worker_logging(id, caps, slots, &[], Stdio::null())
    }

    /// A worker with `extra` arguments whose standard error goes to `stderr`; it has the
    /// cluster's token in its environment (`--token` in `extra` overrides it).
    pub fn add_worker_logging(&mut self, id: &str, caps: &str, slots: u32, extra: &[&str], stderr: Stdio) -> usize {
        self.add_worker_on(None, id, caps, slots, extra, stderr)
    }

    /// [`Cluster::add_worker_logging`] on `host` (one of [`Cluster::hosts`]; `None`: this one).
    pub fn add_worker_on(
        &mut self,
        host: Option<&str>,
        id: &str,
        caps: &str,
        slots: u32,
        extra: &[&str],
        stderr: Stdio,
    ) -> usize {
        let child = self
            .command(host)
            .args([
                "worker",
                "--cluster",
                &self.cluster,
                "--connect",
                &self.endpoint,
                "--id",
                id,
                "--caps",
                caps,
                "--slots",
                &slots.to_string(),
            ])
            .args(extra)
            .arg("--data-dir")
            .arg(self.store.path().join(format!("worker-{id}")))
            .env("G2A_TOKEN", TOKEN)
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .expect("worker");
        self.workers.push(child);
        self.workers.len() - 1
    }

    /// The `g2a` binary to run on `host` (`None`: this one).
    pub fn command(&self, host: Option<&str>) -> Command {
        match (host, &self.hosts) {
            (None, _) => Command::new(env!("CARGO_BIN_EXE_g2a")),
            (Some(h), Some(hosts)) => hosts.command(h, env!("CARGO_BIN_EXE_g2a")),
            (Some(h), None) => panic!("this cluster has no host `{h}`: start it with Cluster::on_hosts"),
        }
    }

    pub fn g2a(&self, args: &[&str]) -> std::process::Output {
        let mut cmd = self.command(self.coordinator_host.as_deref());
        cmd.args(args).args(["--cluster", &self.cluster, "--connect", &self.endpoint, "--timeout", "3"]);
        cmd.env_remove("G2A_TOKEN");
        if let Some(t) = &self.client_token {
            cmd.env("G2A_TOKEN", t);
        }
        cmd.output().expect("g2a")
    }

    /// A raw Zenoh client session to this cluster's coordinator (what any peer can open).
    pub fn peer(&self) -> zenoh::Session {
        let mut zc = zenoh::Config::default();
        zc.insert_json5("mode", "\"client\"").expect("mode");
        zc.insert_json5("connect/endpoints", &format!("[\"{}\"]", self.endpoint)).expect("connect");
        zc.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
        zenoh::Wait::wait(zenoh::open(zc)).expect("open a zenoh session")
    }

    /// One call on `key` from `session`; the reply's payload, if one came within 5 s.
    pub fn ask(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Option<Vec<u8>> {
        let replies =
            zenoh::Wait::wait(session.get(key).payload(payload).timeout(Duration::from_secs(5))).expect("get");
        let reply = replies.recv_timeout(Duration::from_secs(5)).ok().flatten()?;
        reply.result().ok().map(|s| s.payload().to_bytes().into_owned())
    }

    pub fn submit(&self, spec: &str) -> String {
        let f = self.store.path().join(format!("spec-{}.toml", fnv(spec)));
        std::fs::write(&f, spec).expect("spec");
        let o = self.g2a(&["submit", f.to_str().expect("utf8"), "--token", TOKEN]);
        assert!(o.status.success(), "submit failed: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    pub fn status(&self) -> Option<serde_json::Value> {
        let o = self.g2a(&["status", "--json"]);
        o.status.success().then(|| serde_json::from_slice(&o.stdout).ok()).flatten()
    }

    pub fn counts(&self, pipeline: &str) -> std::collections::BTreeMap<String, u64> {
        let s = self.status().unwrap_or_default();
        s["pipelines"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|p| p["name"] == pipeline)
            .flat_map(|p| p["counts"].as_object().cloned().unwrap_or_default())
            .map(|(k, v)| (k, v.as_u64().unwrap_or(0)))
            .collect()
    }

    pub fn wait_done(&self, pipeline: &str, total: u64, limit: Duration) -> std::collections::BTreeMap<String, u64> {
        let t = Instant::now();
        loop {
            let c = self.counts(pipeline);
            let done = c.get("completed").copied().unwrap_or(0) + c.get("failed").copied().unwrap_or(0);
            if done == total {
                return c;
            }
            assert!(t.elapsed() < limit, "pipeline {pipeline} stuck at {c:?}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for w in &mut self.workers {
            let _ = w.kill();
            let _ = w.wait();
        }
        self.kill_coordinator();
    }
}

pub fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3))
}

/// A plain HTTP/1.0 GET on loopback: status line and body.
pub fn http_get(addr: &str, path: &str) -> (String, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").expect("write");
    let mut out = String::new();
    s.read_to_string(&mut out).expect("read");
    let (head, body) = out.split_once("\r\n\r\n").unwrap_or((&out, ""));
    (head.lines().next().unwrap_or("").to_string(), body.to_string())
}

/// The value of the first sample in Prometheus text `text` whose line starts with `name` and
/// contains `label` (`""` for any).
pub fn metric(text: &str, name: &str, label: &str) -> Option<f64> {
    text.lines().filter(|l| l.starts_with(name) && l.contains(label)).find_map(|l| l.rsplit(' ').next()?.parse().ok())
}

pub fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill").args([sig, &child.id().to_string()]).status().expect("kill").success();
    assert!(ok, "kill {sig} failed");
}

/// The history a stopped coordinator left in its store, read as `g2a ... --store` reads it.
pub struct History(pub coordinator::service::StoreReader);

impl History {
    /// Opens the store folder `store` (no coordinator may hold it).
    pub fn open(store: &std::path::Path) -> Self {
        History(coordinator::service::StoreReader::open(store).expect("the store opens"))
    }

    /// The tasks of `pipeline`'s current revision.
    pub fn tasks(&self, pipeline: &str) -> Vec<protocol::msg::TaskView> {
        match self.0.call(&protocol::msg::Control::Status { pipeline: Some(pipeline.into()), counts_only: false }) {
            protocol::msg::ControlReply::Status(mut s) => s.pipelines.pop().expect("the pipeline").tasks,
            other => panic!("no status from the store: {other:?}"),
        }
    }

    /// A task's log.
    pub fn log(&self, task: &protocol::TaskId) -> protocol::msg::TaskLog {
        match self.0.call(&protocol::msg::Control::Logs { task: task.clone() }) {
            protocol::msg::ControlReply::Logs(log) => log,
            other => panic!("no log for {task}: {other:?}"),
        }
    }

    /// The attempts whose completion a task's history records, oldest first.
    pub fn completions(&self, task: &protocol::TaskId) -> Vec<u32> {
        let log = self.log(task);
        log.events.iter().filter(|e| e.text.starts_with("completed:")).map(|e| e.attempt).collect()
    }

    /// An artifact's bytes.
    pub fn bytes(&self, id: &protocol::ArtifactId) -> Vec<u8> {
        let blobs = self.0.artifacts();
        let mut bytes = Vec::new();
        loop {
            let (total, chunk) = blobs.read_chunk(id, bytes.len() as u64, 4 << 20).expect("readable");
            bytes.extend_from_slice(&chunk);
            if bytes.len() as u64 >= total || chunk.is_empty() {
                return bytes;
            }
        }
    }
}

/// The input ids an `echo` (or `sleep`) output lists, after its first line (its task).
pub fn echoed_inputs(bytes: &[u8]) -> Vec<String> {
    String::from_utf8_lossy(bytes).lines().skip(1).map(str::to_string).collect()
}
