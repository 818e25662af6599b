//! MCAP episodes round-trip, are written atomically, and bad files are named.

mod common;

use sim_workers::{Episode, EpisodeJob, OperatorKind, RecordSettings, Split, record_many};

fn record(dir: &std::path::Path, jobs: &[EpisodeJob]) -> Vec<sim_workers::Recorded> {
    let settings = RecordSettings { width: 64, height: 64, ..Default::default() };
    record_many(&common::suite(), jobs, dir, settings, 2, &|_| {}).expect("record")
}

#[test]
fn episode_round_trips_through_mcap() {
    let dir = tempfile::tempdir().expect("tmp");
    let job = EpisodeJob { task: "block_on_mat".into(), split: Split::Train, seed: 3, operator: OperatorKind::Expert };
    let rec = record(dir.path(), std::slice::from_ref(&job));
    let path = &rec[0].path;
    let ep = Episode::read(path).expect("read");
    common::keep_seed("episode", "block_on_mat-3.mcap", &std::fs::read(path).expect("episode bytes"));
    common::keep_seed("png", "first_frame.png", &sim_workers::preview::png_bytes(&ep.first_frame));
    assert!(ep.result.success);
    assert_eq!(ep.frames.len(), ep.actions.len() + 1);
    assert_eq!(ep.states.len(), ep.frames.len());
    assert_eq!(ep.info.scene.task, "block_on_mat");
    assert_eq!(ep.info.scene.seed, 3);
    assert_eq!((ep.first_frame.width, ep.first_frame.height), (64, 64));
    assert!(ep.actions.last().expect("action").terminate, "the final step of a success carries terminate");
    assert!(ep.actions[..ep.actions.len() - 1].iter().all(|a| !a.terminate));
    let space = &ep.info.action_space;
    for a in &ep.actions {
        let decoded = space.decode(&a.tokens).expect("decode");
        for (k, (x, y)) in a.delta.iter().zip(&decoded).enumerate() {
            assert!((x - y).abs() <= space.bin_width(k).expect("dim") / 2.0 + 1e-12);
        }
    }
    // Writing what was read gives the same bytes: nothing is lost on the way.
    let again = dir.path().join("again.mcap");
    ep.write(&again).expect("write");
    let (a, b) = (std::fs::read(path).expect("a"), std::fs::read(&again).expect("b"));
    assert!(a == b, "rewriting a read episode changed it ({} vs {} bytes)", a.len(), b.len());
    assert_eq!(Episode::read(&again).expect("reread"), ep);
}

#[test]
fn foxglove_image_channels_use_the_foxglove_schema() {
    let dir = tempfile::tempdir().expect("tmp");
    let job = EpisodeJob { task: "pick_block".into(), split: Split::Train, seed: 1, operator: OperatorKind::Expert };
    let rec = record(dir.path(), &[job]);
    let bytes = std::fs::read(&rec[0].path).expect("read");
    let mut seen = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("stream") {
        let m = m.expect("message");
        let schema = m.channel.schema.as_ref().map(|s| (s.name.clone(), s.encoding.clone()));
        seen.insert(m.channel.topic.clone(), (schema, m.channel.message_encoding.clone()));
    }
    let img = Some(("foxglove.CompressedImage".to_string(), "jsonschema".to_string()));
    assert_eq!(seen["/camera/front"], (img.clone(), "json".to_string()));
    assert_eq!(seen["/camera/first_frame"], (img, "json".to_string()));
    for topic in ["/robot/state", "/action", "/episode/info", "/episode/result", "/scene/poses"] {
        assert!(seen.contains_key(topic), "missing {topic}");
    }
}

#[test]
fn truncated_or_foreign_files_are_refused_with_their_name() {
    let dir = tempfile::tempdir().expect("tmp");
    let job = EpisodeJob { task: "pick_block".into(), split: Split::Train, seed: 2, operator: OperatorKind::Expert };
    let rec = record(dir.path(), &[job]);
    let bytes = std::fs::read(&rec[0].path).expect("read");
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let err = Episode::read(&cut).expect_err("truncated").to_string();
    assert!(err.contains("cut.mcap"), "{err}");
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file").expect("write");
    assert!(Episode::read(&junk).expect_err("junk").to_string().contains("junk.mcap"));
}

#[test]
fn parallel_recording_leaves_only_complete_files() {
    let dir = tempfile::tempdir().expect("tmp");
    let jobs: Vec<EpisodeJob> = (0..4)
        .map(|seed| EpisodeJob {
            task: "press_button".into(),
            split: Split::Eval(sim_workers::Level::MTG),
            seed,
            operator: OperatorKind::Expert,
        })
        .collect();
    let rec = record(dir.path(), &jobs);
    assert_eq!(rec.len(), 4);
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 4, "{names:?}");
    assert!(names.iter().all(|n| n.ends_with(".mcap")), "{names:?}");
    for r in &rec {
        Episode::read(&r.path).expect("every file is a whole episode");
    }
}

/// Recording onto a disk that fills up fails, naming the file, and leaves only whole
/// episodes: nothing at an episode's name until it is complete, and no temporary file.
#[test]
fn recording_onto_a_full_disk_fails_and_leaves_only_complete_files() {
    let job = |seed| EpisodeJob {
        task: "press_button".into(),
        split: Split::Eval(sim_workers::Level::MTG),
        seed,
        operator: OperatorKind::Expert,
    };
    let sizing = tempfile::tempdir().expect("tmp");
    let one = record(sizing.path(), &[job(0)]);
    let bytes = std::fs::metadata(&one[0].path).expect("an episode").len();
    // Room for about two and a half episodes.
    let root = tempfile::tempdir().expect("tmp");
    let disk = root.path().join("disk");
    std::fs::create_dir_all(&disk).expect("mount point");
    let size = (bytes * 5 / 2).div_ceil(4096) * 4096;
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(&disk)
        .output()
        .expect("mount");
    assert!(
        mounted.status.success(),
        "this test mounts a small tmpfs to fill a disk, which needs root (CI runs as root): {}",
        String::from_utf8_lossy(&mounted.stderr)
    );
    struct Unmount<'a>(&'a std::path::Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg("-l").arg(self.0).status();
        }
    }
    let _unmount = Unmount(&disk);
    let jobs: Vec<EpisodeJob> = (0..6).map(job).collect();
    let settings = RecordSettings { width: 64, height: 64, ..Default::default() };
    let err = record_many(&common::suite(), &jobs, &disk, settings, 2, &|_| {}).expect_err("the disk is full");
    let text = err.to_string();
    assert!(text.contains(".mcap") && text.to_lowercase().contains("space"), "{text}");
    let names: Vec<String> = std::fs::read_dir(&disk)
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.is_empty() && names.len() < jobs.len(), "{names:?}");
    for name in &names {
        assert!(name.ends_with(".mcap"), "a temporary file was left behind: {names:?}");
        Episode::read(&disk.join(name)).expect("every file left is a whole episode");
    }
    // Recording an episode again where there is no room for it keeps the one there.
    let kept = jobs.iter().find(|j| names.contains(&j.file_name())).expect("a recorded job");
    let before = std::fs::read(disk.join(kept.file_name())).expect("the episode");
    record_many(&common::suite(), std::slice::from_ref(kept), &disk, settings, 1, &|_| {})
        .expect_err("no room for another episode");
    let after = std::fs::read(disk.join(kept.file_name())).expect("the episode is still there");
    assert!(after == before, "a failed rewrite changed the episode that was there");
}

#[test]
fn a_png_whose_header_names_a_huge_frame_is_refused_before_anything_is_allocated() {
    // Found by the `png` fuzz target: a header of 255 x 4,294,903,104 pixels made the decoder
    // ask for 3 TB and abort the process.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz-png-huge-header.png");
    let err = sim_workers::preview::decode_png(&std::fs::read(path).expect("the crash input")).expect_err("refused");
    assert!(err.contains("pixels a frame may have"), "{err}");
    let frame = sim_workers::Frame { width: 4, height: 2, rgb: vec![9; 24] };
    assert_eq!(sim_workers::preview::decode_png(&sim_workers::preview::png_bytes(&frame)), Ok(frame));
}

#[test]
fn an_mcap_whose_record_claims_a_huge_length_is_refused_before_anything_is_allocated() {
    // Found by the `episode` and `pair` fuzz targets: a record inside a chunk claimed about
    // 6e18 bytes, and the mcap crate's message stream reserved that much and aborted.
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let episode = std::fs::read(data.join("fuzz-episode-huge-record.mcap")).expect("the episode crash input");
    let err = Episode::from_mcap(&episode, std::path::Path::new("e.mcap")).expect_err("refused").to_string();
    assert!(err.contains("e.mcap"), "{err}");
    let pair = std::fs::read(data.join("fuzz-pair-huge-record.mcap")).expect("the pair crash input");
    let err = sim_workers::pair::Pair::from_mcap(&pair, std::path::Path::new("p.mcap")).expect_err("refused");
    assert!(err.to_string().contains("p.mcap"), "{err}");
}
