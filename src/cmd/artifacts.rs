//! `g2a artifacts ls|get|lineage|gc|cat`: the stored artifacts, from a running cluster or,
//! with `--store`, from a stopped cluster's store folder.

use std::path::PathBuf;

use anyhow::bail;
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use protocol::msg::{Control, ControlReply};
use zenoh::Wait;

use super::cluster::{ClusterArgs, client_call, expect_ok, open_client, read_call, store_reader};

/// `g2a artifacts ...`.
#[derive(Debug, clap::Subcommand)]
pub enum ArtifactsCommand {
    /// List stored artifacts.
    Ls {
        #[command(flatten)]
        cluster: ClusterArgs,
        /// Read this store folder, which no coordinator is serving, instead of asking the
        /// cluster (the coordinator's `--store`, or DIR/store after `g2a run --out DIR`).
        #[arg(long)]
        store: Option<PathBuf>,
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
    /// Write one artifact's bytes (checked against its id) from a store folder that no
    /// coordinator is serving: the coordinator's `--store`, or DIR/store after `g2a run --out
    /// DIR`. Reads the small outputs kept in the database as well as the blob files.
    Cat {
        /// Artifact id (64 hex digits).
        id: String,
        /// The store folder (holds `db` and `blobs`).
        #[arg(long)]
        store: PathBuf,
        /// Output file; standard output when absent.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Which task (and inputs) made an artifact.
    Lineage {
        /// Artifact id (64 hex digits).
        id: String,
        #[command(flatten)]
        cluster: ClusterArgs,
        /// Read this store folder, which no coordinator is serving, instead of asking the cluster.
        #[arg(long)]
        store: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Remove the artifacts nothing references.
    Gc {
        #[command(flatten)]
        cluster: ClusterArgs,
    },
}

/// One artifact's bytes from a store folder no coordinator is serving, checked against `id`.
fn read_offline(store: &std::path::Path, id: &protocol::ArtifactId) -> anyhow::Result<Vec<u8>> {
    let reader = store_reader(store)?;
    let artifacts = reader.artifacts();
    if !artifacts.contains(id) {
        bail!("artifact {id} is not in the store {} (`g2a artifacts ls --store` lists them)", store.display());
    }
    Ok(artifacts.get(id)?)
}

/// Runs `g2a artifacts ...`.
pub fn artifacts(cmd: ArtifactsCommand) -> anyhow::Result<()> {
    match cmd {
        ArtifactsCommand::Ls { cluster, store, json } => {
            let list = match read_call(&cluster, store.as_deref(), &Control::Artifacts)? {
                ControlReply::Artifacts(list) => list,
                ControlReply::Refused(m) => bail!("{m}"),
                other => bail!("unexpected reply {other:?}"),
            };
            if json {
                outln!("{}", serde_json::to_string_pretty(&list)?)?;
            } else {
                let mut t = Table::new();
                t.load_preset(UTF8_FULL_CONDENSED).set_header(["artifact", "bytes", "made by"]);
                for a in &list {
                    t.add_row([
                        a.id.to_string(),
                        a.size_bytes.to_string(),
                        a.producer.as_ref().map(ToString::to_string).unwrap_or_else(|| "-".into()),
                    ]);
                }
                outln!("{t}")?;
                outln!("{} artifacts", list.len())?;
            }
            Ok(())
        }
        ArtifactsCommand::Lineage { id, cluster, store, json } => {
            let id = protocol::ArtifactId::try_from(id).map_err(|e| anyhow::anyhow!(e))?;
            let l = match read_call(&cluster, store.as_deref(), &Control::Lineage { id })? {
                ControlReply::Lineage(l) => l,
                ControlReply::Refused(m) => bail!("{m}"),
                other => bail!("unexpected reply {other:?}"),
            };
            if json {
                outln!("{}", serde_json::to_string_pretty(&l)?)?;
            } else {
                outln!("artifact {}\nmade by  {} (kind {}, attempt {})", l.id, l.task, l.kind, l.attempt)?;
                for i in &l.inputs {
                    outln!("input    {i}")?;
                }
            }
            Ok(())
        }
        ArtifactsCommand::Get { id, out, cluster } => {
            let id = protocol::ArtifactId::try_from(id).map_err(|e| anyhow::anyhow!(e))?;
            let session = open_client(&cluster)?;
            let tmp = tempfile::tempdir()?;
            let cache = blobstore::BlobStore::open(tmp.path())?;
            let got = worker::transfer::download(&session, &cluster.cluster, &id, &cache, &cluster.token());
            let _ = session.close().wait();
            let got = got.map_err(|e| anyhow::anyhow!(e).context(format!("at {}", cluster.connect.join(", "))))?;
            // The cache and the destination may be on different file systems: copy, then rename.
            super::write_whole(&out, |part| std::fs::copy(&got.path, part).map(drop))?;
            outln!("wrote {} ({} bytes)", out.display(), got.bytes)?;
            Ok(())
        }
        ArtifactsCommand::Cat { id, store, out } => {
            let id = protocol::ArtifactId::try_from(id).map_err(|e| anyhow::anyhow!(e))?;
            let bytes = read_offline(&store, &id)?;
            match out {
                Some(out) => {
                    super::write_whole(&out, |part| std::fs::write(part, &bytes))?;
                    eprintln!("wrote {} ({} bytes)", out.display(), bytes.len());
                }
                None => super::write_stdout(&bytes)?,
            }
            Ok(())
        }
        ArtifactsCommand::Gc { cluster } => expect_ok(client_call(&cluster, &Control::ArtifactGc)?),
    }
}
