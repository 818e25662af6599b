//! Zenoh's TLS and user/password authentication through `--zenoh-config` files: a
//! coordinator listening on `tls/` with a certificate of a test CA and a password
//! dictionary, a worker and the CLI connecting with the CA and their credentials; a noop
//! pipeline completes, and a client with a wrong password is refused.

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
    let spawn = |config: &Path, args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_g2a"))
            .env("G2A_ZENOH_CONFIG", config)
            .env("G2A_TOKEN", common::TOKEN)
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn")
    };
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
