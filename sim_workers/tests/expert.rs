//! The scripted expert and the teleop operator solve every task family.

mod common;

use sim_workers::{EndReason, Env, Operator, OperatorKind, SceneSpec, Split};

fn run(suite: &sim_workers::Suite, task: &str, split: Split, seed: u64, kind: OperatorKind) -> (EndReason, u32) {
    let (reason, steps, _) = run_measured(suite, task, split, seed, kind);
    (reason, steps)
}

/// How the episode ended, its steps, and the grip centre's closest approach to the task's
/// start point.
fn run_measured(
    suite: &sim_workers::Suite,
    task: &str,
    split: Split,
    seed: u64,
    kind: OperatorKind,
) -> (EndReason, u32, Option<f64>) {
    let mut env = Env::new(suite, SceneSpec::sample(suite, task, split, seed).expect("scene")).expect("env");
    assert_eq!(env.closest_approach(), None, "no approach is measured before unstowing");
    env.unstow().expect("unstow");
    let mut op: Box<dyn Operator> = kind.build(seed);
    loop {
        let a = op.act(&env);
        if let Some(r) = env.step(&a).expect("step").done {
            return (r, env.steps(), env.closest_approach());
        }
    }
}

#[test]
fn expert_solves_every_task_on_a_few_seeds() {
    let suite = common::suite();
    let mut failures = Vec::new();
    for task in &suite.tasks {
        let split = common::split_of(&suite, &task.name);
        for seed in 100..103 {
            let (reason, steps, closest) = run_measured(&suite, &task.name, split, seed, OperatorKind::Expert);
            if reason != EndReason::Success {
                failures.push(format!("{} seed {seed}: {reason:?} after {steps} steps", task.name));
            }
            // The expert passes through its own start point (within its waypoint tolerance).
            match closest {
                Some(d) if d <= 0.015 => {}
                other => failures.push(format!("{} seed {seed}: closest approach {other:?} m", task.name)),
            }
        }
    }
    assert!(failures.is_empty(), "expert failures: {failures:#?}");
}

#[test]
fn teleop_solves_the_seen_tasks_and_differs_from_the_expert() {
    let suite = common::suite();
    let mut ok = 0;
    let mut total = 0;
    let mut longer = 0;
    for task in &suite.teleop.tasks {
        for seed in 200..202 {
            let (reason, steps) = run(&suite, task, Split::Teleop, seed, OperatorKind::Teleop);
            let (_, expert_steps) = run(&suite, task, Split::Teleop, seed, OperatorKind::Expert);
            total += 1;
            ok += u32::from(reason == EndReason::Success);
            longer += u32::from(steps > expert_steps);
        }
    }
    assert!(ok * 10 >= total * 8, "teleop succeeded on {ok}/{total}");
    assert!(longer * 2 >= total, "teleop took longer than the expert on only {longer}/{total} episodes");
}

#[test]
fn a_terminate_action_ends_the_episode_without_success() {
    let suite = common::suite();
    let mut env = common::env(&suite, "pick_block", Split::Train, 1);
    env.unstow().expect("unstow");
    let a = protocol::Action { delta: vec![0.0; 4], gripper_closed: false, terminate: true };
    let out = env.step(&a).expect("step");
    assert_eq!(out.done, Some(EndReason::Terminated));
    assert!(!out.success);
}

#[test]
fn an_idle_policy_hits_the_step_limit() {
    let suite = common::suite();
    let mut env = common::env(&suite, "press_button", Split::Eval(sim_workers::Level::MTG), 3);
    env.unstow().expect("unstow");
    let idle = protocol::Action { delta: vec![0.0; 4], gripper_closed: false, terminate: false };
    let before = env.closest_approach().expect("the button is a start point");
    let mut last = None;
    for _ in 0..env.max_steps() {
        last = env.step(&idle).expect("step").done;
    }
    assert_eq!(last, Some(EndReason::StepLimit));
    // An arm that holds its ready pose gets no closer than it started, and that is far.
    let after = env.closest_approach().expect("measured");
    assert!((after - before).abs() < 0.005 && after > 0.05, "idle approach {before} -> {after} m");
}
