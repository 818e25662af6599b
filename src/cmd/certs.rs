//! `g2a cluster certs`: a certificate authority and a certificate for the coordinator and
//! each worker or client, with the Zenoh configuration file each process starts from, for a
//! cluster over TLS. By default the TLS is mutual: a peer without a certificate of this CA
//! cannot connect at all.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use rcgen::{
    BasicConstraints, Certificate, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose,
};

/// `g2a cluster ...`.
#[derive(Debug, Subcommand)]
pub enum ClusterCommand {
    /// Write a CA, certificates and Zenoh configuration files for a cluster over TLS.
    Certs(CertsArgs),
}

/// `g2a cluster certs`.
#[derive(Debug, Args)]
pub struct CertsArgs {
    /// Folder to write into; refused if it holds a CA already, so no key is overwritten.
    #[arg(long, default_value = "out/certs")]
    out: PathBuf,
    /// Names and addresses the coordinator is dialled at (its certificate's subject
    /// alternative names), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "localhost,127.0.0.1")]
    coordinator: Vec<String>,
    /// One certificate for each worker or client, by name (letters, digits, `-`, `_`).
    #[arg(long, value_delimiter = ',', default_value = "worker,client")]
    names: Vec<String>,
    /// Server authentication only: workers and clients need no certificate of their own.
    #[arg(long)]
    no_mtls: bool,
    /// Days the certificates are valid.
    #[arg(long, default_value_t = 365)]
    days: u32,
    /// Print JSON (the files written).
    #[arg(long)]
    json: bool,
}

/// Runs `g2a cluster ...`.
pub fn run(command: ClusterCommand) -> anyhow::Result<()> {
    match command {
        ClusterCommand::Certs(a) => certs(a),
    }
}

/// Writes `text` to `dir/name`, readable by its owner alone when it is a key.
fn write(dir: &Path, name: &str, text: &str, secret: bool) -> anyhow::Result<PathBuf> {
    use std::os::unix::fs::OpenOptionsExt;
    let path = dir.join(name);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(if secret { 0o600 } else { 0o644 })
        .open(&path)
        .with_context(|| format!("creating {}", path.display()))?;
    std::io::Write::write_all(&mut f, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

fn params(sans: Vec<String>, common_name: &str, days: u32) -> anyhow::Result<CertificateParams> {
    let mut p = CertificateParams::new(sans).context("a subject alternative name is neither a DNS name nor an IP")?;
    p.distinguished_name.push(DnType::CommonName, common_name);
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::days(1);
    p.not_after = now + time::Duration::days(i64::from(days));
    Ok(p)
}

fn certs(a: CertsArgs) -> anyhow::Result<()> {
    if a.days == 0 {
        bail!("--days must be at least 1");
    }
    if let Some(bad) = a
        .names
        .iter()
        .find(|n| n.is_empty() || *n == "coordinator" || *n == "ca" || !n.chars().all(protocol::ids::is_name_char))
    {
        bail!("--names: `{bad}` must be letters, digits, `-` or `_`, and not `coordinator` or `ca`");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let dir = a.out.canonicalize().with_context(|| format!("resolving {}", a.out.display()))?;
    if dir.join("ca.key").exists() {
        bail!("{} holds a CA already (ca.key); write into another folder, or remove it first", dir.display());
    }
    let mtls = !a.no_mtls;
    let gen_key = || KeyPair::generate().context("generating a key pair");
    let ca_key = gen_key()?;
    let mut ca = params(Vec::new(), "gen2act cluster CA", a.days)?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_cert = ca.self_signed(&ca_key).context("signing the CA")?;
    let mut files =
        vec![write(&dir, "ca.crt", &ca_cert.pem(), false)?, write(&dir, "ca.key", &ca_key.serialize_pem(), true)?];
    let issue = |sans: Vec<String>, name: &str| -> anyhow::Result<(Certificate, KeyPair)> {
        let mut p = params(sans, name, a.days)?;
        p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        let key = gen_key()?;
        let cert = p.signed_by(&key, &ca_cert, &ca_key).with_context(|| format!("signing {name}'s certificate"))?;
        Ok((cert, key))
    };
    let path = |p: &Path| p.display().to_string();
    let ca_path = path(&dir.join("ca.crt"));
    let (cert, key) = issue(a.coordinator.clone(), "coordinator")?;
    files.push(write(&dir, "coordinator.crt", &cert.pem(), false)?);
    files.push(write(&dir, "coordinator.key", &key.serialize_pem(), true)?);
    let coordinator = serde_json::json!({ "transport": { "link": { "tls": {
        "root_ca_certificate": ca_path,
        "listen_private_key": path(&dir.join("coordinator.key")),
        "listen_certificate": path(&dir.join("coordinator.crt")),
        "enable_mtls": mtls,
    }}}});
    files.push(write(&dir, "coordinator.json5", &serde_json::to_string_pretty(&coordinator)?, false)?);
    for name in &a.names {
        let mut tls = serde_json::json!({ "root_ca_certificate": ca_path, "enable_mtls": mtls });
        if mtls {
            let (cert, key) = issue(vec![name.clone()], name)?;
            files.push(write(&dir, &format!("{name}.crt"), &cert.pem(), false)?);
            files.push(write(&dir, &format!("{name}.key"), &key.serialize_pem(), true)?);
            tls["connect_private_key"] = path(&dir.join(format!("{name}.key"))).into();
            tls["connect_certificate"] = path(&dir.join(format!("{name}.crt"))).into();
        }
        let config = serde_json::json!({ "transport": { "link": { "tls": tls } } });
        files.push(write(&dir, &format!("{name}.json5"), &serde_json::to_string_pretty(&config)?, false)?);
    }
    if a.json {
        let list: Vec<String> = files.iter().map(|f| path(f)).collect();
        outln!("{}", serde_json::json!({ "dir": path(&dir), "mtls": mtls, "files": list }))?;
        return Ok(());
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(["file", "what"]);
    for f in &files {
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let what = match name.rsplit_once('.').map(|(_, x)| x) {
            Some("key") if name == "ca.key" => "the CA's key: keep it off the cluster's hosts",
            Some("key") => "a private key (mode 600)",
            Some("crt") => "a certificate",
            _ => "a Zenoh configuration (--zenoh-config or G2A_ZENOH_CONFIG)",
        };
        t.add_row([name, what.to_string()]);
    }
    outln!("{t}")?;
    let host = a.coordinator.first().map(String::as_str).unwrap_or("localhost");
    outln!(
        "{} TLS: G2A_ZENOH_CONFIG={}/coordinator.json5 g2a coordinator --listen tls/{host}:7447 ...; \
         each worker or client: G2A_ZENOH_CONFIG={}/NAME.json5 ... --connect tls/{host}:7447",
        if mtls { "mutual" } else { "server-authenticated" },
        path(&dir),
        path(&dir)
    )?;
    Ok(())
}
