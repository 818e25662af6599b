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

/// Neither the robot data nor the teleop data, opt-in tasks included, shows an OTG object
/// type on the table, as the manipulated object or as a distractor.
#[test]
fn robot_and_teleop_data_never_show_an_otg_object_type() {
    let suite = common::suite();
    let otg: Vec<&str> = suite
        .draw(Split::Eval(sim_workers::Level::OTG))
        .all_tasks()
        .filter_map(|t| suite.task(t))
        .map(|t| t.object.as_str())
        .collect();
    assert_eq!(otg, ["mug", "mug", "bowl", "sponge"]);
    for split in [Split::Train, Split::Teleop] {
        for task in suite.draw(split).all_tasks() {
            for seed in 0..20 {
                let s = SceneSpec::sample(&suite, task, split, seed).expect("scene");
                for o in s.objects.iter().filter(|o| o.on_table) {
                    assert!(!otg.contains(&o.type_name.as_str()), "{split} {task} seed {seed} shows a {}", o.type_name);
                }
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

/// A renderer that drew other scenes before draws a scene exactly as a fresh one does, and
/// a scene's rollout with the same actions is the same bit for bit: a worker's history never
/// leaks into an episode (the matched comparisons and the placement test rely on it).
#[test]
fn a_reused_renderer_and_a_replayed_rollout_match_fresh_ones() {
    let suite = common::suite();
    let a = common::env(&suite, "pick_can", Split::Eval(sim_workers::Level::MG), 3);
    let mut b = common::env(&suite, "push_block", Split::Eval(sim_workers::Level::G), 1000);
    let mut used = common::renderer(&a, 64);
    let mut a = a;
    let _ = used.render(a.data_mut()).expect("render a");
    let _ = used.render_depth_seg(a.data_mut()).expect("depth and segmentation of a");
    let _ = used.render(a.data_mut()).expect("render a again");
    // Another renderer on the same thread (the human-video generator has its own), dropped
    // while the first one's context is current: it must free its own GL objects only.
    let mut other = common::renderer(&a, 64);
    let _ = other.render(a.data_mut()).expect("render a with another renderer");
    let _ = used.render(a.data_mut()).expect("render a with the first one");
    drop(other);
    used.prepare(b.model()).expect("prepare");
    let after = used.render(b.data_mut()).expect("b after a");
    let mut fresh = common::renderer(&b, 64);
    let first = fresh.render(b.data_mut()).expect("b fresh");
    assert!(after.rgb == first.rgb, "a renderer that drew another scene draws this one differently");
    let run = |r: &mut sim_workers::Renderer| {
        let mut env = common::env(&suite, "push_block", Split::Eval(sim_workers::Level::G), 1000);
        r.prepare(env.model()).expect("prepare");
        env.unstow().expect("unstow");
        let mut frames = Vec::new();
        for k in 0..6 {
            let a = protocol::Action {
                delta: vec![0.01 * k as f64, -0.01, -0.02, 0.0],
                gripper_closed: k > 3,
                terminate: false,
            };
            env.step(&a).expect("step");
            frames.push(r.render(env.data_mut()).expect("frame").rgb);
        }
        (frames, env.data().qpos().to_vec())
    };
    let (fa, qa) = run(&mut used);
    let (fb, qb) = run(&mut fresh);
    assert!(qa == qb, "the same actions moved the scene differently");
    assert!(fa == fb, "the same rollout rendered differently");
}

/// Every scene the sampler draws, as one digest: a change to the sampler that changes any
/// scene (the order of its random draws, say) changes the tasks' scenes and so every cached
/// episode and result, and must be made on purpose, with this digest updated in the same
/// change. It covers every task in every split and level that has it, seeds 0 to 4, and
/// every activity's chained scene.
#[test]
fn the_sampler_draws_the_scenes_it_always_drew() {
    let suite = common::suite();
    let mut all = String::new();
    for task in &suite.tasks {
        for split in suite.memberships(&task.name) {
            for seed in 0..5 {
                let s = SceneSpec::sample(&suite, &task.name, split, seed).expect("scene");
                all.push_str(&serde_json::to_string(&s).expect("json"));
            }
        }
    }
    for (name, activity) in &suite.activities {
        for seed in 0..5 {
            let s = SceneSpec::sample_chain(&suite, &activity.steps, Split::Eval(activity.level), seed)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            all.push_str(&serde_json::to_string(&s).expect("json"));
        }
    }
    let digest = protocol::ArtifactId::of(all.as_bytes()).to_string();
    assert_eq!(
        digest, "c39636e8d33a9a700cd8ee610da2813d8b630d19132037f3d159497bbfd17d4b",
        "the sampler's scenes changed"
    );
}
