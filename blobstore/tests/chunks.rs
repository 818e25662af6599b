//! Chunked assembly: in order, resumable, checked as a whole, nothing stored on a mismatch.

use blobstore::{BlobError, BlobStore, ChunkProgress};
use protocol::ArtifactId;

#[test]
fn chunks_assemble_into_a_checked_blob_and_resume_where_they_stopped() {
    let dir = tempfile::tempdir().expect("tmp");
    let store = BlobStore::open(dir.path()).expect("open");
    let bytes: Vec<u8> = (0..10_000u32).map(|i| (i * 7 % 251) as u8).collect();
    let id = ArtifactId::of(&bytes);
    let total = bytes.len() as u64;
    assert_eq!(store.put_chunk("u1", &id, 0, total, &bytes[..4000]).expect("c0"), ChunkProgress::Need(4000));
    // A repeated chunk (a lost reply, resent) and an early one are answered with where to go on.
    assert_eq!(store.put_chunk("u1", &id, 0, total, &bytes[..4000]).expect("again"), ChunkProgress::Need(4000));
    assert_eq!(store.put_chunk("u1", &id, 8000, total, &bytes[8000..]).expect("early"), ChunkProgress::Need(4000));
    assert!(!store.contains(&id), "not stored before it is whole");
    assert_eq!(store.put_chunk("u1", &id, 4000, total, &bytes[4000..8000]).expect("c1"), ChunkProgress::Need(8000));
    assert_eq!(store.put_chunk("u1", &id, 8000, total, &bytes[8000..]).expect("c2"), ChunkProgress::Stored);
    assert_eq!(store.get(&id).expect("get"), bytes);
    // A stored blob is not uploaded twice.
    assert_eq!(store.put_chunk("u2", &id, 0, total, &bytes[..10]).expect("have"), ChunkProgress::Stored);
    let (t, part) = store.read_chunk(&id, 9000, 4096).expect("read");
    assert_eq!((t, part.as_slice()), (total, &bytes[9000..]));
    assert!(matches!(store.read_chunk(&ArtifactId::of(b"x"), 0, 1), Err(BlobError::Missing(_))));
}

#[test]
fn a_corrupted_chunked_upload_stores_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let store = BlobStore::open(dir.path()).expect("open");
    let id = ArtifactId::of(b"0123456789");
    assert_eq!(store.put_chunk("u", &id, 0, 10, b"01234").expect("c0"), ChunkProgress::Need(5));
    let err = store.put_chunk("u", &id, 5, 10, b"5678X").expect_err("mismatch");
    assert!(matches!(err, BlobError::HashMismatch { .. }), "{err}");
    assert!(store.list().expect("list").is_empty());
    let err = store.put_chunk("u", &id, 5, 10, b"56789-too-long").expect_err("past end");
    assert!(matches!(err, BlobError::ChunkPastEnd { .. }), "{err}");
    // After the failure the upload starts over from byte 0.
    assert_eq!(store.put_chunk("u", &id, 0, 10, b"0123456789").expect("whole"), ChunkProgress::Stored);
}

#[test]
fn abandoned_partial_uploads_are_counted_and_swept_when_idle() {
    let dir = tempfile::tempdir().expect("tmp");
    let store = BlobStore::open(dir.path()).expect("open");
    let id = ArtifactId::of(b"0123456789");
    assert_eq!(store.put_chunk("u", &id, 0, 10, b"01234").expect("c0"), ChunkProgress::Need(5));
    assert_eq!(store.partial_bytes(), 5);
    // Not idle long enough: kept, and the upload resumes.
    assert_eq!(store.sweep_partials(std::time::Duration::from_secs(3600)).expect("sweep"), (0, 0));
    assert_eq!(store.put_chunk("u", &id, 5, 10, b"5").expect("c1"), ChunkProgress::Need(6));
    // Idle past the expiry: removed, and a sender that comes back starts over.
    assert_eq!(store.sweep_partials(std::time::Duration::ZERO).expect("sweep"), (1, 6));
    assert_eq!(store.partial_bytes(), 0);
    assert_eq!(store.put_chunk("u", &id, 6, 10, b"6789").expect("late"), ChunkProgress::Need(0));
    assert!(store.list().expect("list").is_empty(), "nothing half-written was stored");
}
