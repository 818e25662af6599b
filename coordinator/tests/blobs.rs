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
    let (collectable, kept) = store.collectable(&keep, std::time::Duration::ZERO).expect("gc");
    assert_eq!((collectable, kept), (vec![(ArtifactId::of(b"drop"), 4)], 1));
    assert!(store.contains(&ArtifactId::of(b"drop")), "finding what gc may remove removes nothing");
    store.remove(&ArtifactId::of(b"drop")).expect("remove");
    store.remove(&ArtifactId::of(b"drop")).expect("a blob already gone is no error");
    assert!(store.contains(&ArtifactId::of(b"keep")) && !store.contains(&ArtifactId::of(b"drop")));
}

/// The coordinator's gc plans without a lock, then removes with the references read again:
/// what became referenced in between (an output whose report was accepted) stays.
#[test]
fn gc_keeps_what_became_referenced_after_it_planned() {
    use coordinator::blobs::{Artifacts, SMALL_TREE};
    let dir = tempfile::tempdir().expect("tmp");
    let db = sled::open(dir.path().join("db")).expect("db");
    let a = Artifacts::new(
        BlobStore::open(&dir.path().join("blobs")).expect("open"),
        db.open_tree(SMALL_TREE).expect("tree"),
        dir.path().join("db"),
    );
    let (small, late_small) = (b"small".to_vec(), b"small, accepted late".to_vec());
    for bytes in [&small, &late_small] {
        a.put_small(bytes, &ArtifactId::of(bytes)).expect("put small");
    }
    let (file, late_file) =
        (a.files().put(b"a file").expect("put"), a.files().put(b"a file, accepted late").expect("put"));
    let plan = a.collectable(&BTreeSet::new(), std::time::Duration::ZERO).expect("plan");
    let now: BTreeSet<ArtifactId> = [ArtifactId::of(&late_small), late_file.clone()].into_iter().collect();
    let r = a.remove_unless(plan, &now).expect("gc");
    assert_eq!((r.removed, r.kept), (2, 2), "{r:?}");
    assert!(a.contains(&ArtifactId::of(&late_small)) && a.contains(&late_file), "a late reference was removed");
    assert!(!a.contains(&ArtifactId::of(&small)) && !a.contains(&file), "the unreferenced stayed");
}

#[test]
fn small_artifacts_live_in_the_database_and_read_like_files() {
    use coordinator::blobs::{Artifacts, ChunkProgress, SMALL_TREE};
    let dir = tempfile::tempdir().expect("tmp");
    let db_path = dir.path().join("db");
    let artifacts = |db: &sled::Db| {
        Artifacts::new(
            BlobStore::open(&dir.path().join("blobs")).expect("open"),
            db.open_tree(SMALL_TREE).expect("tree"),
            db_path.clone(),
        )
    };
    let small = b"a small output".to_vec();
    let id = ArtifactId::of(&small);
    let file;
    {
        let db = sled::open(&db_path).expect("db");
        let a = artifacts(&db);
        // Bytes that do not hash to the announced id are refused and leave nothing.
        let err = a.put_small(b"other bytes", &id).expect_err("mismatch");
        assert!(matches!(err, BlobError::HashMismatch { .. }), "{err}");
        assert!(!a.contains(&id));
        a.put_small(&small, &id).expect("put");
        assert!(a.contains(&id));
        // An upload of the same bytes is answered at once.
        assert_eq!(a.put_chunk("u", &id, 0, small.len() as u64, &small).expect("chunk"), ChunkProgress::Stored);
        file = a.files().put(b"an uploaded file").expect("file");
        assert_eq!(a.get(&id).expect("get"), small);
        assert_eq!(a.read_chunk(&id, 2, 5).expect("chunk"), (small.len() as u64, small[2..7].to_vec()));
        assert_eq!(a.read_chunk(&id, 100, 5).expect("past the end"), (small.len() as u64, Vec::new()));
        assert_eq!(a.size(&id).expect("size"), Some(small.len() as u64));
        let mut want = vec![(id.clone(), small.len() as u64), (file.clone(), 16)];
        want.sort();
        assert_eq!(a.list().expect("list"), want);
        // Young artifacts are kept even when nothing refers to them; old unreferenced ones go.
        let keep = BTreeSet::new();
        assert_eq!(a.gc(&keep, std::time::Duration::from_secs(600)).expect("gc").removed, 0);
        db.flush().expect("flush");
    }
    // Durable with the database's flush: a reopened store still has it, both parts, as the
    // coordinator (and `g2a artifacts cat`) open the folder.
    let (_store, a) = coordinator::service::open_store(dir.path()).expect("reopen");
    assert_eq!(a.get(&id).expect("after reopen"), small);
    assert_eq!(a.get(&file).expect("the uploaded file"), b"an uploaded file");
    // sled locks the database: a second opener (a tool beside a running coordinator) is
    // refused, not given a second view of it.
    assert!(coordinator::service::open_store(dir.path()).is_err(), "the database is locked while open");
    let r = a.gc(&BTreeSet::from([id.clone()]), std::time::Duration::ZERO).expect("gc");
    assert_eq!((r.removed, r.kept), (1, 1), "the unreferenced file goes, the kept small artifact stays");
    let r = a.gc(&BTreeSet::new(), std::time::Duration::ZERO).expect("gc");
    assert_eq!(r.removed, 1);
    assert!(!a.contains(&id) && a.list().expect("list").is_empty());
    assert!(matches!(a.get(&id), Err(BlobError::Missing(_))));
}

#[test]
fn a_store_reader_answers_reads_and_refuses_changes() {
    use coordinator::service::{StoreReader, open_store};
    use protocol::msg::{Control, ControlReply};
    let dir = tempfile::tempdir().expect("tmp");
    // A store whose coordinator stored one small output and stopped.
    let id = ArtifactId::of(b"records");
    {
        let (store, a) = open_store(dir.path()).expect("create");
        a.put_small(b"records", &id).expect("put");
        coordinator::Store::flush(&store).expect("flush");
    }
    let r = StoreReader::open(dir.path()).expect("open");
    match r.call(&Control::Status { pipeline: None, counts_only: false }) {
        ControlReply::Status(s) => assert!(s.pipelines.is_empty(), "{s:?}"),
        other => panic!("status: {other:?}"),
    }
    match r.call(&Control::Artifacts) {
        ControlReply::Artifacts(list) => {
            assert_eq!(list.len(), 1);
            assert_eq!((&list[0].id, list[0].size_bytes, &list[0].producer), (&id, 7, &None));
        }
        other => panic!("artifacts: {other:?}"),
    }
    assert_eq!(r.artifacts().get(&id).expect("bytes"), b"records");
    assert!(matches!(r.call(&Control::Lineage { id: id.clone() }), ControlReply::Refused(_)), "no task made it");
    // A call that changes the cluster is refused.
    let cancel = Control::Cancel { pipeline: "p".into() };
    match r.call(&cancel) {
        ControlReply::Refused(m) => assert!(m.contains("running coordinator"), "{m}"),
        other => panic!("cancel: {other:?}"),
    }
    // The reader holds the store's lock while it is open.
    assert!(open_store(dir.path()).is_err());
}
