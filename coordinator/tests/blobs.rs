//! The content-addressed blob store: verified on arrival, atomic, garbage-collected.

use std::collections::BTreeSet;

use coordinator::blobs::{BlobError, BlobStore};
use protocol::ArtifactId;

#[test]
fn blobs_round_trip_and_are_content_addressed() {
    let dir = tempfile::tempdir().expect("tmp");
    let store = BlobStore::open(dir.path()).expect("open");
    let a = store.put(b"hello").expect("put");
    assert_eq!(a, ArtifactId::of(b"hello"));
    assert_eq!(store.put(b"hello").expect("again"), a);
    assert_eq!(store.get(&a).expect("get"), b"hello");
    let big: Vec<u8> = (0..3_000_000u32).map(|i| (i % 251) as u8).collect();
    let (b, size) = store.put_reader(big.as_slice(), Some(&ArtifactId::of(&big))).expect("stream");
    assert_eq!(size, big.len() as u64);
    assert_eq!(store.get(&b).expect("big"), big);
    assert_eq!(store.list().expect("list").len(), 2);
}

#[test]
fn a_corrupted_transfer_is_refused_and_leaves_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let store = BlobStore::open(dir.path()).expect("open");
    let announced = ArtifactId::of(b"the real bytes");
    let err = store.put_reader(b"the real bytez".as_slice(), Some(&announced)).expect_err("mismatch");
    assert!(matches!(err, BlobError::HashMismatch { .. }), "{err}");
    assert!(store.list().expect("list").is_empty());
    assert_eq!(std::fs::read_dir(dir.path().join("tmp")).expect("tmp").count(), 0, "a partial file was left behind");
    assert!(matches!(store.get(&announced), Err(BlobError::Missing(_))));
    // A blob damaged on disk is caught when read.
    let id = store.put(b"intact").expect("put");
    std::fs::write(store.path_of(&id), b"damaged").expect("damage");
    assert!(matches!(store.get(&id), Err(BlobError::HashMismatch { .. })));
}

#[test]
fn leftovers_of_a_crash_are_cleared_and_gc_keeps_only_what_is_referenced() {
    let dir = tempfile::tempdir().expect("tmp");
    {
        let store = BlobStore::open(dir.path()).expect("open");
        store.put(b"keep").expect("put");
        store.put(b"drop").expect("put");
        std::fs::write(dir.path().join("tmp").join("123-0"), b"half a blob").expect("partial");
    }
    let store = BlobStore::open(dir.path()).expect("reopen");
    assert_eq!(std::fs::read_dir(dir.path().join("tmp")).expect("tmp").count(), 0);
    let keep: BTreeSet<ArtifactId> = [ArtifactId::of(b"keep")].into_iter().collect();
    let report = store.gc(&keep, std::time::Duration::ZERO).expect("gc");
    assert_eq!((report.removed, report.kept, report.bytes_freed), (1, 1, 4));
    assert!(store.contains(&ArtifactId::of(b"keep")) && !store.contains(&ArtifactId::of(b"drop")));
}
