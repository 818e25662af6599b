//! Zenoh's TLS through `--zenoh-config` files. With user/password authentication: a
//! coordinator listening on `tls/` with a certificate of a test CA (`openssl`) and a
//! password dictionary, a worker and the CLI connecting with the CA and their credentials;
//! a noop pipeline completes, and a client with a wrong password is refused. With mutual
//! TLS from `g2a cluster certs`: the same pipeline completes, and a peer without a
//! certificate of the cluster's CA (none, or one of another CA) cannot connect at all.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::free_port;

fn openssl(dir: &Path, args: &[&str]) {
    let o =
        Command::new("openssl").args(args).current_dir(dir).output().expect("openssl (scripts/setup.sh installs it)");
    assert!(o.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

struct Killed(Vec<Child>);

impl Drop for Killed {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A daemon (`g2a coordinator` or `g2a worker`) started from Zenoh configuration `config`,
/// with the test cluster's token.
fn spawn(config: &Path, args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_g2a"))
        .env("G2A_ZENOH_CONFIG", config)
        .env("G2A_TOKEN", common::TOKEN)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn")
}

fn g2a(config: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_g2a")).env("G2A_ZENOH_CONFIG", config).args(args).output().expect("g2a")
}

#[test]
fn a_cluster_runs_over_tls_with_password_authentication() {
    let dir = tempfile::tempdir().expect("dir");
    let d = dir.path();
    // A test CA, and a certificate for 127.0.0.1 signed by it.
    openssl(
        d,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "ca.key",
            "-out",
            "ca.crt",
            "-days",
            "2",
            "-subj",
            "/CN=g2a-test-ca",
        ],
    );
    openssl(
        d,
        &[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "server.key",
            "-out",
            "server.csr",
            "-subj",
            "/CN=localhost",
        ],
    );
    std::fs::write(d.join("ext.cnf"), "subjectAltName=IP:127.0.0.1,DNS:localhost\n").expect("ext");
    openssl(
        d,
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.crt",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            "server.crt",
            "-days",
            "2",
            "-extfile",
            "ext.cnf",
        ],
    );
    std::fs::write(d.join("users.txt"), "g2a:correct-horse\n").expect("users");
    let p = |f: &str| d.join(f).display().to_string();
    let router = d.join("coordinator.json5");
    std::fs::write(
        &router,
        format!(
            r#"{{ transport: {{ link: {{ tls: {{ listen_private_key: "{}", listen_certificate: "{}", root_ca_certificate: "{}" }} }},
                auth: {{ usrpwd: {{ user: "g2a", password: "correct-horse", dictionary_file: "{}" }} }} }} }}"#,
            p("server.key"),
            p("server.crt"),
            p("ca.crt"),
            p("users.txt")
        ),
    )
    .expect("router config");
    let client = d.join("client.json5");
    let client_with = |password: &str| {
        format!(
            r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}" }} }}, auth: {{ usrpwd: {{ user: "g2a", password: "{password}" }} }} }} }}"#,
            p("ca.crt")
        )
    };
    std::fs::write(&client, client_with("correct-horse")).expect("client config");
    let wrong = d.join("wrong.json5");
    std::fs::write(&wrong, client_with("battery-staple")).expect("wrong config");

    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let cluster = format!("tls-{}", std::process::id());
    let store = p("store");
    let coordinator = spawn(
        &router,
        &[
            "coordinator",
            "--cluster",
            &cluster,
            "--listen",
            &endpoint,
            "--token",
            common::TOKEN,
            "--http",
            "off",
            "--store",
            &store,
        ],
    );
    let data = p("worker");
    let worker = spawn(
        &client,
        &["worker", "--cluster", &cluster, "--connect", &endpoint, "--caps", "test", "--id", "w1", "--data-dir", &data],
    );
    let _procs = Killed(vec![coordinator, worker]);
    let at = ["--cluster", cluster.as_str(), "--connect", endpoint.as_str(), "--timeout", "3"];

    let t = Instant::now();
    loop {
        let o = g2a(&client, &[&["workers", "--json"][..], &at].concat());
        if o.status.success() && String::from_utf8_lossy(&o.stdout).contains("\"w1\"") {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "the worker never joined over TLS");
        std::thread::sleep(Duration::from_millis(300));
    }
    let noop = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/noop.toml");
    let o = g2a(&client, &[&["submit", noop, "--token", common::TOKEN][..], &at].concat());
    assert!(o.status.success(), "submit over TLS: {}", String::from_utf8_lossy(&o.stderr));
    let t = Instant::now();
    loop {
        let o = g2a(&client, &[&["status", "noop", "--json"][..], &at].concat());
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_default();
        let c = &v["pipelines"][0]["counts"];
        // examples/noop.toml: 21 tasks, none of which fails.
        if c["completed"].as_u64() == Some(21) {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "the noop pipeline did not finish over TLS: {v}");
        std::thread::sleep(Duration::from_millis(300));
    }
    // A wrong password is refused by the router's authentication.
    let o = g2a(&wrong, &[&["workers"][..], &at].concat());
    assert!(!o.status.success(), "a client with a wrong password was let in");
    assert!(String::from_utf8_lossy(&o.stderr).contains("no coordinator"), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_cluster_runs_over_mutual_tls_from_g2a_cluster_certs_and_a_peer_without_a_certificate_cannot_connect() {
    let dir = tempfile::tempdir().expect("dir");
    let d = dir.path();
    let certs = |out: &str, names: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_g2a"))
            .args(["cluster", "certs", "--out", &d.join(out).display().to_string(), "--names", names, "--json"])
            .args(["--coordinator", "127.0.0.1,localhost"])
            .output()
            .expect("g2a cluster certs");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
        assert_eq!(v["mtls"], true, "{v}");
        d.join(out)
    };
    let ours = certs("ours", "w1,client");
    let theirs = certs("theirs", "rogue");
    // Writing into a folder that holds a CA already is refused, and overwrites nothing.
    let key = std::fs::read(ours.join("ca.key")).expect("ca.key");
    let o = Command::new(env!("CARGO_BIN_EXE_g2a"))
        .args(["cluster", "certs", "--out", &ours.display().to_string()])
        .output()
        .expect("g2a cluster certs");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("holds a CA already"));
    assert_eq!(std::fs::read(ours.join("ca.key")).expect("ca.key"), key);
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(ours.join("w1.key")).expect("w1.key").permissions().mode();
    assert_eq!(mode & 0o077, 0, "a private key is readable by others: {mode:o}");

    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let cluster = format!("mtls-{}", std::process::id());
    let store = d.join("store").display().to_string();
    let coordinator = spawn(
        &ours.join("coordinator.json5"),
        &["coordinator", "--cluster", &cluster, "--listen", &endpoint, "--http", "off", "--store", &store],
    );
    let data = d.join("worker").display().to_string();
    let worker = spawn(
        &ours.join("w1.json5"),
        &["worker", "--cluster", &cluster, "--connect", &endpoint, "--caps", "test", "--id", "w1", "--data-dir", &data],
    );
    let _procs = Killed(vec![coordinator, worker]);
    let at = ["--cluster", cluster.as_str(), "--connect", endpoint.as_str(), "--timeout", "3"];
    let client = ours.join("client.json5");
    let noop = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/noop.toml");
    let t = Instant::now();
    while !g2a(&client, &[&["submit", noop, "--token", common::TOKEN][..], &at].concat()).status.success() {
        assert!(t.elapsed() < Duration::from_secs(30), "the coordinator never answered over mutual TLS");
        std::thread::sleep(Duration::from_millis(300));
    }
    let t = Instant::now();
    loop {
        let o = g2a(&client, &[&["status", "noop", "--json"][..], &at].concat());
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_default();
        if v["pipelines"][0]["counts"]["completed"].as_u64() == Some(21) {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "the noop pipeline did not finish over mutual TLS: {v}");
        std::thread::sleep(Duration::from_millis(300));
    }

    // A peer that trusts the cluster's CA but has no certificate, and one whose certificate
    // another CA signed, can neither connect nor so answer or make a call.
    let bare = d.join("bare.json5");
    let ca = ours.join("ca.crt").display().to_string();
    std::fs::write(&bare, format!(r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{ca}" }} }} }} }}"#))
        .expect("bare config");
    let foreign = d.join("foreign.json5");
    let text = std::fs::read_to_string(theirs.join("rogue.json5")).expect("rogue.json5");
    let their_ca = theirs.join("ca.crt").display().to_string();
    std::fs::write(&foreign, text.replace(&their_ca, &ca)).expect("foreign config");
    for (what, config) in [("no certificate", &bare), ("another CA's certificate", &foreign)] {
        let mut zc = zenoh::Config::from_file(config).expect("config");
        zc.insert_json5("mode", "\"client\"").expect("mode");
        zc.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]")).expect("connect");
        zc.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
        assert!(zenoh::Wait::wait(zenoh::open(zc)).is_err(), "a peer with {what} connected");
        let o = g2a(config, &[&["status"][..], &at].concat());
        assert!(!o.status.success(), "a client with {what} was answered");
    }
}
