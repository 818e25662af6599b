//! Long-horizon chains: one table for every step, each step starting where the previous one
//! left things, and the scripted expert getting through the built-in activities.

mod common;

use sim_workers::{EndReason, Env, Expert, Operator, SceneSpec, Split};

/// Runs the expert through one step from `spec`; returns how it ended and the environment
/// after retracting the arm (creating the shared 64 px renderer on first use).
fn expert_step(suite: &sim_workers::Suite, spec: SceneSpec, r: &mut Option<sim_workers::Renderer>) -> (EndReason, Env) {
    let mut env = Env::new(suite, spec).expect("env");
    env.unstow().expect("unstow");
    let mut op = Expert::new();
    let reason = loop {
        let a = op.act(&env);
        if let Some(reason) = env.step(&a).expect("step").done {
            break reason;
        }
    };
    env.retract().expect("retract");
    if r.is_none() {
        *r = Some(common::renderer(&env, 64));
    }
    (reason, env)
}

#[test]
fn the_expert_gets_through_every_builtin_activity_and_each_step_starts_from_the_last_frame() {
    let suite = common::suite();
    assert!(suite.activities.len() >= 3, "the built-in planner has too few activities");
    let mut renderer = None;
    let mut failures = Vec::new();
    for (name, activity) in &suite.activities {
        let split = Split::Eval(activity.level);
        for seed in 10..12 {
            let mut spec = SceneSpec::sample_chain(&suite, &activity.steps, split, seed).expect("chain scene");
            // Every step's object is on the table from the start.
            for step in &activity.steps {
                let task = suite.task_or_err(step).expect("task");
                if suite.object_type(task).is_some() {
                    assert!(
                        spec.objects.iter().any(|o| o.type_name == task.object && o.on_table),
                        "{name} seed {seed}: no {} on the table",
                        task.object
                    );
                }
            }
            for (i, step) in activity.steps.iter().enumerate() {
                if i > 0 {
                    assert_eq!(&spec.task, step);
                }
                let (reason, mut env) = expert_step(&suite, spec.clone(), &mut renderer);
                if reason != EndReason::Success {
                    failures.push(format!("{name} seed {seed} step {i} ({step}): {reason:?}"));
                    break;
                }
                let Some(next) = activity.steps.get(i + 1) else { break };
                let r = renderer.as_mut().expect("renderer");
                r.prepare(env.model()).expect("prepare");
                let last = r.render(env.data_mut()).expect("last frame");
                spec = spec.continued(&suite, next, env.scene_state()).expect("continue");
                // The next step's first frame (what its human video is generated from) is
                // the previous step's last frame.
                let mut fresh = Env::new(&suite, spec.clone()).expect("next env");
                r.prepare(fresh.model()).expect("prepare");
                let first = r.render(fresh.data_mut()).expect("first frame");
                let differing = last.rgb.iter().zip(&first.rgb).filter(|(a, b)| a.abs_diff(**b) > 2).count();
                assert!(
                    differing * 1000 <= last.rgb.len(),
                    "{name} seed {seed}: step {} starts from another frame than step {i} ended on ({differing} values differ)",
                    i + 1
                );
                // And from the same physical state.
                let (a, b) = (env.scene_state(), fresh.scene_state());
                for (k, (p, q)) in a.objects.iter().zip(&b.objects).enumerate() {
                    let d = (0..3).map(|j| (p.0[j] - q.0[j]).abs()).fold(0.0, f64::max);
                    assert!(d < 1e-9, "object {k} moved by {d} between the steps");
                }
                assert!((a.drawer - b.drawer).abs() < 1e-9 && (a.door - b.door).abs() < 1e-9);
            }
        }
    }
    eprintln!("expert chain failures: {failures:?}");
    // The expert is the upper bound a policy is measured against; it should rarely fail.
    assert!(failures.len() <= 1, "expert chain failures: {failures:#?}");
}

#[test]
fn a_chain_of_tasks_from_another_level_or_without_their_object_is_refused() {
    let suite = common::suite();
    let err = SceneSpec::sample_chain(
        &suite,
        &["open_drawer".into(), "open_door".into()],
        Split::Eval(sim_workers::Level::MG),
        1,
    )
    .expect_err("open_door is not an MG task");
    assert!(err.to_string().contains("open_door"), "{err}");
    // A scene whose can is parked off the table (the first seed that has one): a chain cannot
    // continue into picking it.
    let parked = (1..200)
        .map(|seed| SceneSpec::sample(&suite, "open_drawer", Split::Eval(sim_workers::Level::MG), seed).expect("scene"))
        .find(|spec| spec.objects.iter().any(|o| o.type_name == "can" && !o.twin && !o.on_table));
    let spec = parked.expect("some seed of open_drawer at MG parks a can off the table");
    let env = Env::new(&suite, spec.clone()).expect("env");
    let err = spec.continued(&suite, "pick_can", env.scene_state()).expect_err("the can is parked");
    assert!(err.to_string().contains("sample_chain"), "{err}");
    assert!(SceneSpec::sample_chain(&suite, &[], Split::Eval(sim_workers::Level::MG), 1).is_err());
}
