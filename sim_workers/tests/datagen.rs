//! Local dataset generation: episodes, generated videos and tracks, and a manifest that
//! lists them consistently; reproducible; tampering is caught.

mod common;

use sim_workers::datagen::{DatagenConfig, Manifest, jobs_for, read_checked};
use sim_workers::{RecordSettings, Split};

fn config(suite: &sim_workers::Suite) -> DatagenConfig {
    DatagenConfig {
        jobs: jobs_for(suite, Split::Train, &["pick_block".into(), "open_drawer".into()], 0..2).expect("jobs"),
        record: RecordSettings { width: 64, height: 64, ..Default::default() },
        video_frames: 10,
        video_fps: 4.0,
        implausible_rate: 0.5,
        queries: 16,
        object_share: 0.5,
        hand_share: 0.0,
    }
}

#[test]
fn datagen_writes_a_consistent_paired_dataset() {
    let suite = common::suite();
    let dir = tempfile::tempdir().expect("tmp");
    let m = sim_workers::datagen::run(&suite, &config(&suite), dir.path(), 2, &|_| {}).expect("datagen");
    assert_eq!(m.pairs.len(), 4);
    assert_eq!(Manifest::read(dir.path()).expect("manifest"), m);
    for rec in &m.pairs {
        let (episode, pair) = read_checked(dir.path(), rec).expect("pair");
        assert!(rec.success && episode.result.success, "{}: the expert demo failed", rec.episode);
        assert!(
            pair.frames[0] == episode.first_frame,
            "{}: the video does not start from the episode's first frame",
            rec.pair
        );
        assert_eq!(pair.frames.len(), 10);
        assert_eq!((pair.tau_g.tracks.frames, pair.tau_g.tracks.points), (10, 16));
        assert_eq!((pair.tau_r.tracks.frames, pair.tau_r.tracks.points), (episode.frames.len(), 16));
        assert_eq!(pair.info.plausibility, rec.plausibility);
        assert_eq!(pair.info.prompt, format!("A person {}, static camera", rec.instruction));
        assert_eq!(pair.episode.file, rec.episode);
        assert!(pair.tau_g.queries.iter().all(|q| q.t == 0
            && q.xy[0] >= 0.0
            && q.xy[0] < 64.0
            && q.xy[1] >= 0.0
            && q.xy[1] < 64.0));
    }
}

#[test]
fn datagen_is_reproducible_and_catches_tampering() {
    let suite = common::suite();
    let (a, b) = (tempfile::tempdir().expect("a"), tempfile::tempdir().expect("b"));
    let cfg = config(&suite);
    let m = sim_workers::datagen::run(&suite, &cfg, a.path(), 2, &|_| {}).expect("a");
    sim_workers::datagen::run(&suite, &cfg, b.path(), 1, &|_| {}).expect("b");
    for rec in &m.pairs {
        for (sub, f) in [("episodes", &rec.episode), ("pairs", &rec.pair)] {
            let (x, y) = (
                std::fs::read(a.path().join(sub).join(f)).expect("x"),
                std::fs::read(b.path().join(sub).join(f)).expect("y"),
            );
            assert!(x == y, "{sub}/{f} differs between two runs");
        }
    }
    assert_eq!(
        std::fs::read(a.path().join("manifest.json")).expect("m"),
        std::fs::read(b.path().join("manifest.json")).expect("m")
    );

    let rec = &m.pairs[0];
    let ep = a.path().join("episodes").join(&rec.episode);
    let mut bytes = std::fs::read(&ep).expect("episode");
    let last = bytes.len() - 20;
    bytes[last] ^= 0xff;
    std::fs::write(&ep, &bytes).expect("write");
    let err = read_checked(a.path(), rec).expect_err("tampered").to_string();
    assert!(err.contains(&rec.episode) && err.contains("BLAKE3"), "{err}");
    std::fs::remove_file(a.path().join("pairs").join(&rec.pair)).expect("rm");
    let err = Manifest::read(a.path()).expect_err("missing").to_string();
    assert!(err.contains(&rec.pair) && err.contains("missing"), "{err}");
}

/// Six-frame videos with twelve queries: generated from the demo's first frame, or recorded
/// apart from it (with a seed salt of its own).
fn small_pair(recorded: bool) -> sim_workers::datagen::PairSettings {
    sim_workers::datagen::PairSettings {
        video_frames: 6,
        video_fps: 4.0,
        queries: 12,
        object_share: 0.5,
        hand_share: 0.0,
        seed_salt: if recorded { 7919 } else { 0 },
        recorded,
    }
}

#[test]
fn a_recorded_episode_replays_to_the_same_tracks_and_a_tampered_one_is_refused() {
    use sim_workers::datagen::{HumanSource, PairSettings, make_pair, replay_truth};
    use sim_workers::{SimHumanConfig, SimHumanGenerator};
    let suite = common::suite();
    let job = jobs_for(&suite, Split::Train, &["push_block".into()], 3..4).expect("jobs").remove(0);
    let settings = RecordSettings { width: 64, height: 64, ..Default::default() };
    let mut renderer = None;
    let mut op = job.operator.build(job.seed);
    let (episode, _, truth) =
        sim_workers::record::run_episode_with_truth(&suite, &job, op.as_mut(), &mut renderer, settings, true)
            .expect("record");
    let truth = truth.expect("truth");
    // What a `generate` task does with an episode recorded elsewhere: replay it.
    let replayed = replay_truth(&suite, &episode, &mut renderer).expect("replay");
    let cfg = small_pair(false);
    let link = || sim_workers::pair::EpisodeLink { file: "e".into(), blake3: "h".into() };
    let mut g = SimHumanGenerator::new(suite.clone(), SimHumanConfig { width: 64, height: 64, ..Default::default() });
    let a = make_pair(&episode, &truth, link(), HumanSource::Sim(&mut g), &cfg).expect("pair from the recording");
    let b = make_pair(&episode, &replayed, link(), HumanSource::Sim(&mut g), &cfg).expect("pair from the replay");
    assert_eq!(a.tau_r, b.tau_r, "replayed robot tracks equal the recorded ones");
    assert_eq!(a.tau_g, b.tau_g);
    // Half the generated video's queries on the hand, in frames that show it; the robot's
    // tracks and the other half as before.
    let handed = PairSettings { hand_share: 0.5, video_frames: 12, ..cfg };
    let h = make_pair(&episode, &truth, link(), HumanSource::Sim(&mut g), &handed).expect("pair with hand queries");
    let later: Vec<_> = h.tau_g.queries.iter().filter(|q| q.t > 0).collect();
    assert_eq!((h.tau_g.queries.len(), later.len()), (12, 6), "{:?}", h.tau_g.queries);
    assert!(h.tau_r.queries.iter().all(|q| q.t == 0));
    for (n, q) in h.tau_g.queries.iter().enumerate() {
        let (xy, seen) = h.tau_g.tracks.at(q.t as usize, n).expect("point");
        let off = (xy[0] - q.xy[0]).hypot(xy[1] - q.xy[1]);
        assert!(seen && off < 0.01, "query {n} ({q:?}) is not where its track is in its frame: {xy:?}");
    }
    let dir = tempfile::tempdir().expect("dir");
    h.write(&dir.path().join("h.pair.mcap")).expect("write");
    let back = sim_workers::pair::Pair::read(&dir.path().join("h.pair.mcap")).expect("read");
    common::keep_seed("pair", "h.pair.mcap", &std::fs::read(dir.path().join("h.pair.mcap")).expect("pair bytes"));
    assert_eq!(back.tau_g, h.tau_g, "query frames survive the file");
    let mut tampered = episode.clone();
    if let Some(act) = tampered.actions.get_mut(1) {
        act.delta[0] += 0.03;
    }
    let e = replay_truth(&suite, &tampered, &mut renderer).expect_err("diverges").to_string();
    assert!(e.contains("replay diverged"), "{e}");
}

/// The Vid2Robot-style baseline's paired "real" videos: a person doing the robot demo's task
/// on the same object in a scene of its own, never a generation from the demo's first frame,
/// and always plausible.
#[test]
fn a_recorded_video_is_not_generated_from_its_robot_demos_first_frame() {
    use sim_workers::datagen::{HumanSource, make_pair};
    use sim_workers::{SimHumanConfig, SimHumanGenerator};
    let suite = common::suite();
    let jobs = jobs_for(&suite, Split::Train, &["push_block".into(), "pick_block".into()], 5..6).expect("jobs");
    let settings = RecordSettings { width: 64, height: 64, ..Default::default() };
    let mut renderer = None;
    let cfg = small_pair(true);
    let link = || sim_workers::pair::EpisodeLink { file: "e".into(), blake3: "h".into() };
    let mut g = SimHumanGenerator::new(suite.clone(), SimHumanConfig { width: 64, height: 64, ..Default::default() });
    for job in &jobs {
        let mut op = job.operator.build(job.seed);
        let (episode, _, truth) =
            sim_workers::record::run_episode_with_truth(&suite, job, op.as_mut(), &mut renderer, settings, true)
                .expect("record");
        let pair = make_pair(&episode, &truth.expect("truth"), link(), HumanSource::Sim(&mut g), &cfg).expect("pair");
        let spec = &episode.info.scene;
        let seed = pair.info.recorded_scene.expect("a recorded pair names its scene");
        assert_ne!(seed, spec.seed, "{}: recorded in the demo's own scene", job.task);
        assert_ne!(pair.frames[0], episode.first_frame, "{}: the video starts from the demo's first frame", job.task);
        let scene = g.recording_scene(spec, cfg.seed_salt).expect("scene");
        let (a, b) = (spec.target.expect("target"), scene.target.expect("target"));
        assert_eq!((&scene.objects[b].color, scene.objects[b].scale), (&spec.objects[a].color, spec.objects[a].scale));
        let moved =
            (scene.objects[b].pos[0] - spec.objects[a].pos[0]).hypot(scene.objects[b].pos[1] - spec.objects[a].pos[1]);
        assert!(moved > 0.005, "{}: the object stands where the demo's did ({moved} m)", job.task);
        assert_eq!(scene.instruction, spec.instruction);
        assert!(pair.info.plausibility.is_plausible());
    }
    // A generator that makes implausible videos is refused: a recording shows the task done.
    let mut bad = SimHumanGenerator::new(
        suite.clone(),
        SimHumanConfig { implausible: sim_workers::human::Implausible::Share(0.2), ..Default::default() },
    );
    let mut op = jobs[0].operator.build(jobs[0].seed);
    let (episode, _, truth) =
        sim_workers::record::run_episode_with_truth(&suite, &jobs[0], op.as_mut(), &mut renderer, settings, true)
            .expect("record");
    let e =
        make_pair(&episode, &truth.expect("truth"), link(), HumanSource::Sim(&mut bad), &cfg).expect_err("implausible");
    assert!(e.to_string().contains("a recorded video shows the task done"), "{e}");
}
