//! The same (task, level, seed) gives the same scene, state and episode bytes on any run.

mod common;

use sim_workers::{EpisodeJob, OperatorKind, RecordSettings, SceneSpec, Split, run_episode};

#[test]
fn same_seed_same_initial_state_bit_for_bit() {
    let suite = common::suite();
    for task in ["block_on_mat", "open_door", "wipe_spill", "push_bowl"] {
        let split = common::split_of(&suite, task);
        let a = SceneSpec::sample(&suite, task, split, 42).expect("scene");
        let b = SceneSpec::sample(&suite, task, split, 42).expect("scene");
        assert_eq!(a, b);
        assert_eq!(a.to_mjcf(), b.to_mjcf());
        let mut ea = common::env(&suite, task, split, 42);
        let mut eb = common::env(&suite, task, split, 42);
        let bits = |e: &sim_workers::Env| e.data().qpos().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&ea), bits(&eb), "{task}: initial qpos differs");
        ea.unstow().expect("unstow");
        eb.unstow().expect("unstow");
        assert_eq!(bits(&ea), bits(&eb), "{task}: state after unstowing differs");
    }
}

#[test]
fn different_seeds_and_levels_give_different_scenes() {
    let suite = common::suite();
    let a = SceneSpec::sample(&suite, "pick_block", Split::Train, 1).expect("scene");
    let b = SceneSpec::sample(&suite, "pick_block", Split::Train, 2).expect("scene");
    let g = SceneSpec::sample(&suite, "pick_block", Split::Eval(sim_workers::Level::G), 1).expect("scene");
    assert_ne!(a.target_object(), b.target_object());
    let novel = &suite.objects["block"].novel.colors;
    assert!(novel.contains(&g.target_object().expect("block").color), "level G must draw a novel colour");
    let train = &suite.objects["block"].train.colors;
    assert!(train.contains(&a.target_object().expect("block").color));
}

#[test]
fn robot_data_never_shows_an_otg_object_type() {
    let suite = common::suite();
    for task in &suite.train.tasks {
        for seed in 0..20 {
            let s = SceneSpec::sample(&suite, task, Split::Train, seed).expect("scene");
            for o in s.objects.iter().filter(|o| o.on_table) {
                assert!(["block", "can"].contains(&o.type_name.as_str()), "{task} seed {seed} shows a {}", o.type_name);
            }
        }
    }
}

#[test]
fn same_seed_same_episode_bytes() {
    let suite = common::suite();
    let job = EpisodeJob { task: "can_on_mat".into(), split: Split::Train, seed: 7, operator: OperatorKind::Expert };
    let settings = RecordSettings { width: 64, height: 64, ..Default::default() };
    let bytes = |renderer: &mut Option<sim_workers::Renderer>, job: &EpisodeJob| {
        let mut op = job.operator.build(job.seed);
        let (ep, _) = run_episode(&suite, job, op.as_mut(), renderer, settings).expect("episode");
        ep.to_mcap(std::path::Path::new("mem")).expect("mcap")
    };
    let a = bytes(&mut None, &job);
    // A warm renderer that has drawn another scene first must give the same bytes.
    let mut warm = None;
    let other = EpisodeJob {
        task: "wipe_spill".into(),
        split: Split::Eval(sim_workers::Level::MTG),
        seed: 3,
        operator: OperatorKind::Expert,
    };
    let c = bytes(&mut warm, &other);
    let b = bytes(&mut warm, &job);
    assert!(a == b, "two recordings of one seed differ ({} vs {} bytes)", a.len(), b.len());
    assert!(a != c);
}
