//! A target's twin: a second instance of the target's type, in another colour, in the share
//! of scenes the suite's scene distribution states (`twins`), so that the instruction says
//! which object is meant only by its colour, and a video only by its hand.

mod common;

use sim_workers::scene::PlacedObject;
use sim_workers::suite::BUILTIN_SUITE;
use sim_workers::{
    EndReason, Env, Level, Operator, OperatorKind, SceneSpec, SimHumanConfig, SimHumanGenerator, Split, Suite,
};

/// The target's twin in `spec`, if the scene has one on the table.
fn twin_of(spec: &SceneSpec) -> Option<&PlacedObject> {
    spec.objects.iter().find(|o| o.twin && o.on_table)
}

#[test]
fn a_twin_is_the_targets_type_in_another_colour_of_the_same_set_and_stands_apart() {
    let suite = common::suite();
    for (task, split, colours) in [
        ("pick_block", Split::Train, ["red", "blue", "yellow"]),
        ("push_block", Split::Eval(Level::G), ["purple", "orange", "cyan"]),
        ("push_bowl", Split::Eval(Level::OTG), ["white", "orange", "green"]),
    ] {
        let mut with = 0;
        for seed in 0..200 {
            let spec = SceneSpec::sample(&suite, task, split, seed).expect("scene");
            let target = spec.target_object().expect("target");
            assert!(!target.twin, "{task} seed {seed}: the target is never the twin");
            let on_table: Vec<_> = spec.objects.iter().filter(|o| o.twin && o.on_table).collect();
            assert!(on_table.len() <= 1, "{task} seed {seed}: {} twins", on_table.len());
            let Some(twin) = on_table.first() else { continue };
            with += 1;
            assert_eq!(twin.type_name, target.type_name, "{task} seed {seed}");
            assert_ne!(twin.color, target.color, "{task} seed {seed}: the twin has the target's colour");
            assert!(colours.contains(&twin.color.as_str()), "{task} seed {seed}: colour {} not of the set", twin.color);
            let apart = (twin.pos[0] - target.pos[0]).hypot(twin.pos[1] - target.pos[1]);
            assert!(apart >= 0.12 - 1e-9, "{task} seed {seed}: the twin stands {apart:.3} m from the target");
            assert!(
                spec.instruction.contains(&format!("{} {}", target.color, target.type_name)),
                "{task} seed {seed}: {:?} does not name the target's colour",
                spec.instruction
            );
        }
        // The suite's share is 0.5; a crowded scene may have no room for one.
        assert!((70..=120).contains(&with), "{task}: {with} of 200 scenes have a twin");
    }
    // A task without a free target never has one.
    for seed in 0..20 {
        let spec = SceneSpec::sample(&suite, "open_door", Split::Eval(Level::MTG), seed).expect("scene");
        assert!(twin_of(&spec).is_none(), "open_door seed {seed} has a twin");
    }
}

#[test]
fn a_scene_without_a_twin_is_drawn_as_without_twins_and_bad_shares_are_refused() {
    let with = common::suite();
    let text = BUILTIN_SUITE.replace("twins = 0.5\n", "twins = 0.0\n");
    let without = Suite::parse(&text, "no-twins.toml").expect("suite without twins");
    let mut compared = 0;
    for seed in 0..40 {
        let a = SceneSpec::sample(&with, "pick_block", Split::Train, seed).expect("scene");
        let b = SceneSpec::sample(&without, "pick_block", Split::Train, seed).expect("scene");
        assert!(b.objects.iter().all(|o| !o.twin), "twins = 0 parks no twin");
        if twin_of(&a).is_some() {
            continue;
        }
        compared += 1;
        let firsts: Vec<_> = a.objects.iter().filter(|o| !o.twin).cloned().collect();
        assert_eq!(firsts, b.objects, "seed {seed}: the objects moved");
        assert_eq!((a.mat, a.light, a.light_pos, a.instruction.clone()), (b.mat, b.light, b.light_pos, b.instruction));
    }
    assert!(compared > 10, "only {compared} scenes without a twin");
    for bad in ["twins = 1.5\n", "twins = -0.1\n"] {
        let err = Suite::parse(&BUILTIN_SUITE.replacen("twins = 0.5\n", bad, 1), "t").expect_err(bad).to_string();
        assert!(err.contains("scene `train`") && err.contains("0 to 1"), "{err}");
    }
}

#[test]
fn the_expert_takes_the_named_twin_and_leaves_the_other_and_a_recording_keeps_them_apart() {
    let suite = common::suite();
    let (task, split) = ("pick_block", Split::Train);
    let seeds: Vec<u64> = (0..60)
        .filter(|&s| twin_of(&SceneSpec::sample(&suite, task, split, s).expect("scene")).is_some())
        .take(3)
        .collect();
    assert_eq!(seeds.len(), 3, "three pick_block scenes with a twin");
    for &seed in &seeds {
        let spec = SceneSpec::sample(&suite, task, split, seed).expect("scene");
        let twin = spec.objects.iter().position(|o| o.twin && o.on_table).expect("twin");
        let mut env = Env::new(&suite, spec.clone()).expect("env");
        env.unstow().expect("unstow");
        let (rest, _) = env.object_pose(twin).expect("twin pose");
        let mut op: Box<dyn Operator> = OperatorKind::Expert.build(seed);
        let reason = loop {
            let a = op.act(&env);
            if let Some(r) = env.step(&a).expect("step").done {
                break r;
            }
        };
        assert_eq!(reason, EndReason::Success, "seed {seed}: the expert failed with a twin on the table");
        let (end, _) = env.object_pose(twin).expect("twin pose");
        let moved = (end[0] - rest[0]).hypot(end[1] - rest[1]);
        assert!(moved < 0.01 && (end[2] - rest[2]).abs() < 0.01, "seed {seed}: the twin moved {moved:.3} m");
    }
    let g = SimHumanGenerator::new(suite.clone(), SimHumanConfig { width: 64, height: 64, ..Default::default() });
    for seed in 0..60 {
        let spec = SceneSpec::sample(&suite, task, split, seed).expect("scene");
        let scene = g.recording_scene(&spec, 7).expect("recorded scene");
        let target = scene.target_object().expect("target");
        assert_eq!(target.color, spec.target_object().expect("target").color, "seed {seed}");
        if let Some(t) = twin_of(&scene) {
            assert_ne!(t.color, target.color, "seed {seed}: the recording's twin took the target's colour");
        }
    }
}
