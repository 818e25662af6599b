//! Chunked artifact transfers with the coordinator: downloads land in a content-addressed
//! cache (checked against their id before they are usable, so a cached file is always
//! whole), uploads stream a file in chunks that the coordinator checks as a whole. A
//! coordinator that does not answer, or answers wrong, is a [`ExecError::Transport`]; a
//! local file that cannot be read or written is [`ExecError::Storage`].

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;

use blobstore::{BlobError, BlobStore, ChunkProgress};
use protocol::ArtifactId;

use crate::ExecError;
use protocol::Token;
use protocol::msg::{self, BlobChunk, BlobGet, BlobPut, BlobPutReply, CHUNK_BYTES, UploadGrant, keys};

/// How long one chunk may take.
const CHUNK_TIMEOUT: Duration = Duration::from_secs(30);
/// Tries per chunk before a transfer gives up.
const CHUNK_TRIES: u32 = 5;

fn call(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Option<Vec<u8>> {
    crate::call_within(session, key, payload, CHUNK_TIMEOUT)
}

/// What a download did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fetched {
    /// The verified file in the cache.
    pub path: PathBuf,
    /// Bytes moved over the network.
    pub bytes: u64,
    /// Whether the cache already had it.
    pub hit: bool,
}

/// Returns the cached file of `id`, downloading it in chunks first when the cache lacks it.
pub fn download(
    session: &zenoh::Session,
    cluster: &str,
    id: &ArtifactId,
    cache: &BlobStore,
    token: &Token,
) -> Result<Fetched, ExecError> {
    if cache.contains(id) {
        return Ok(Fetched { path: cache.path_of(id), bytes: 0, hit: true });
    }
    // One partial file per download: two slots fetching the same input must not share it.
    static DOWNLOADS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let tag = format!("dl{}-{}", std::process::id(), DOWNLOADS.fetch_add(1, std::sync::atomic::Ordering::Relaxed));
    let got = download_as(session, cluster, id, cache, &tag, token);
    if got.is_err() {
        cache.discard_partial(&tag, id);
    }
    got
}

fn download_as(
    session: &zenoh::Session,
    cluster: &str,
    id: &ArtifactId,
    cache: &BlobStore,
    tag: &str,
    token: &Token,
) -> Result<Fetched, ExecError> {
    let mut offset = 0u64;
    let mut moved = 0u64;
    let mut tries = 0;
    loop {
        let req = BlobGet { id: id.clone(), offset, len: CHUNK_BYTES, token: token.clone() };
        let Some(reply) = call(session, &keys::blob_get(cluster), msg::encode(&req)) else {
            tries += 1;
            if tries >= CHUNK_TRIES {
                return Err(ExecError::Transport(format!(
                    "artifact {id}: no coordinator answered for the chunk at byte {offset}"
                )));
            }
            continue;
        };
        let (header, bytes) = msg::decode_with_bytes::<BlobChunk>(&reply)
            .map_err(|e| ExecError::Transport(format!("artifact {id}: {e}")))?;
        let total = match header {
            BlobChunk::Data { offset: at, total } if at == offset => total,
            BlobChunk::Data { offset: at, .. } => {
                return Err(ExecError::Transport(format!(
                    "artifact {id}: asked for byte {offset}, the coordinator sent byte {at}"
                )));
            }
            BlobChunk::Error(e) => return Err(ExecError::Transport(format!("artifact {id}: {e}"))),
        };
        moved += bytes.len() as u64;
        match cache.put_chunk(tag, id, offset, total, bytes) {
            Ok(ChunkProgress::Stored) => return Ok(Fetched { path: cache.path_of(id), bytes: moved, hit: false }),
            Ok(ChunkProgress::Need(n)) if n == offset && bytes.is_empty() => {
                return Err(ExecError::Transport(format!(
                    "artifact {id}: the coordinator sent an empty chunk at byte {offset} of {total}"
                )));
            }
            // Usually the next chunk; after an interrupted download, where its partial file ends.
            Ok(ChunkProgress::Need(n)) => offset = n,
            // A mismatch removed the partial file: the next try starts over.
            Err(e @ BlobError::Io { .. }) => return Err(ExecError::Storage(format!("download of {id}: {e}"))),
            Err(e) => return Err(ExecError::Transport(format!("download of {id}: {e}"))),
        }
    }
}

/// Hashes a file without reading it into memory.
pub fn hash_file(path: &Path) -> Result<ArtifactId, ExecError> {
    let mut f = std::fs::File::open(path).map_err(|e| ExecError::storage("opening", path, e))?;
    let mut h = blake3::Hasher::new();
    h.update_reader(&mut f).map_err(|e| ExecError::storage("reading", path, e))?;
    Ok(ArtifactId::from_hash(h.finalize()))
}

/// Uploads a file in chunks under `grant`; returns its id once the coordinator has stored it.
pub fn upload(
    session: &zenoh::Session,
    cluster: &str,
    path: &Path,
    tag: &str,
    grant: &UploadGrant,
) -> Result<(ArtifactId, u64), ExecError> {
    try_upload(session, cluster, path, tag, grant).map_err(UploadError::into_inner)
}

/// Why an upload did not finish.
#[derive(Debug)]
pub(crate) enum UploadError {
    /// No coordinator answered: the same upload may succeed later.
    Unanswered(ExecError),
    /// The coordinator or the local file refused it: it will not succeed as it is.
    Failed(ExecError),
}

impl UploadError {
    pub(crate) fn into_inner(self) -> ExecError {
        match self {
            UploadError::Unanswered(e) | UploadError::Failed(e) => e,
        }
    }
}

/// [`upload`], saying whether a failure was for want of an answer.
pub(crate) fn try_upload(
    session: &zenoh::Session,
    cluster: &str,
    path: &Path,
    tag: &str,
    grant: &UploadGrant,
) -> Result<(ArtifactId, u64), UploadError> {
    let failed = UploadError::Failed;
    let id = hash_file(path).map_err(failed)?;
    let mut f = std::fs::File::open(path).map_err(|e| failed(ExecError::storage("opening", path, e)))?;
    let total = f.metadata().map_err(|e| failed(ExecError::storage("reading", path, e)))?.len();
    let mut offset = 0u64;
    let mut moved = 0u64;
    let mut tries = 0;
    let mut buf = vec![0u8; total.min(CHUNK_BYTES) as usize];
    loop {
        use std::io::Seek;
        f.seek(std::io::SeekFrom::Start(offset)).map_err(|e| failed(ExecError::storage("seeking in", path, e)))?;
        let want = (total - offset).min(CHUNK_BYTES) as usize;
        f.read_exact(&mut buf[..want]).map_err(|e| failed(ExecError::storage("reading", path, e)))?;
        let put = BlobPut { upload: tag.to_string(), id: id.clone(), offset, total, grant: grant.clone() };
        let reply = call(session, &keys::blob_put(cluster), msg::encode_with_bytes(&put, &buf[..want]))
            .and_then(|p| msg::decode::<BlobPutReply>(&p).ok());
        match reply {
            Some(BlobPutReply::Stored) => return Ok((id, moved + want as u64)),
            Some(BlobPutReply::Need(n)) if n <= total => {
                moved += want as u64;
                offset = n;
            }
            Some(BlobPutReply::Need(n)) => {
                return Err(failed(ExecError::Transport(format!(
                    "upload of {id}: the coordinator asked for byte {n} of {total}"
                ))));
            }
            Some(BlobPutReply::Refused(e)) => {
                return Err(failed(ExecError::Transport(format!("upload of {id} refused: {e}"))));
            }
            None => {
                tries += 1;
                if tries >= CHUNK_TRIES {
                    return Err(UploadError::Unanswered(ExecError::Transport(format!(
                        "upload of {id}: no coordinator answered for the chunk at byte {offset}"
                    ))));
                }
            }
        }
    }
}
