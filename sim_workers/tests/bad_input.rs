//! Bad input gets one clear error that names the thing and the fix.

mod common;

use sim_workers::{SceneSpec, SimError, Split};

#[test]
fn unknown_task_level_and_membership() {
    let suite = common::suite();
    let e = SceneSpec::sample(&suite, "fly_away", Split::Train, 0).expect_err("unknown task").to_string();
    assert!(e.contains("fly_away") && e.contains("g2a sim tasks"), "{e}");
    let e = Split::parse("XL").expect_err("unknown level").to_string();
    assert!(e.contains("XL") && e.contains("MTG"), "{e}");
    let e = SceneSpec::sample(&suite, "open_door", Split::Train, 0).expect_err("not in train").to_string();
    assert!(e.contains("open_door") && e.contains("train"), "{e}");
}

#[test]
fn broken_mjcf_is_named() {
    let err =
        sim_workers::env::compile("<mujoco><worldbody><geom type='sphere' size='-1'/></worldbody>", "hand-made scene")
            .expect_err("bad model");
    assert!(matches!(err, SimError::Model { .. }));
    assert!(err.to_string().contains("hand-made scene"));
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("broken.xml");
    std::fs::write(&path, "<mujoco><worldbody><body><geom/></worldbody>").expect("write");
    let err = sim_workers::env::load_mjcf(&path).expect_err("bad file").to_string();
    assert!(err.contains("broken.xml") && err.contains("valid MJCF"), "{err}");
    let missing = dir.path().join("missing.xml");
    assert!(sim_workers::env::load_mjcf(&missing).expect_err("missing").to_string().contains("missing.xml"));
}

#[test]
fn missing_egl_names_the_fix() {
    let suite = common::suite();
    let env = common::env(&suite, "pick_block", Split::Train, 0);
    // SAFETY of the test: nothing else in this test binary reads the variable concurrently
    // with this assignment (it is read only when a renderer is created).
    unsafe_env_set("G2A_EGL_LIBRARY", "/nonexistent/libEGL.so.1");
    let err = sim_workers::Renderer::new(env.model(), "front", 32, 32, Default::default()).expect_err("no EGL");
    unsafe_env_remove("G2A_EGL_LIBRARY");
    let msg = err.to_string();
    assert!(msg.contains("/nonexistent/libEGL.so.1") && msg.contains("apt-get install"), "{msg}");
    let err =
        sim_workers::Renderer::new(env.model(), "nope", 32, 32, Default::default()).expect_err("no camera").to_string();
    assert!(err.contains("nope"), "{err}");
}

#[allow(unsafe_code)]
fn unsafe_env_set(k: &str, v: &str) {
    // SAFETY: see the caller; this test file runs as its own process under nextest.
    unsafe { std::env::set_var(k, v) }
}

#[allow(unsafe_code)]
fn unsafe_env_remove(k: &str) {
    // SAFETY: as above.
    unsafe { std::env::remove_var(k) }
}

#[test]
fn a_bad_action_is_refused_and_changes_nothing() {
    let suite = common::suite();
    let mut env = common::env(&suite, "pick_block", Split::Train, 0);
    env.unstow().expect("unstow");
    let before = env.data().qpos().to_vec();
    let short = protocol::Action { delta: vec![0.0; 3], gripper_closed: false, terminate: false };
    assert!(matches!(env.step(&short), Err(SimError::Action(_))));
    let nan = protocol::Action { delta: vec![f64::NAN, 0.0, 0.0, 0.0], gripper_closed: false, terminate: false };
    assert!(matches!(env.step(&nan), Err(SimError::Action(_))));
    assert_eq!(env.data().qpos().to_vec(), before);
    assert_eq!(env.steps(), 0);
}
