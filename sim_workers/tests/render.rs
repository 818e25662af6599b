//! Headless rendering: RGB differs between scenes, the first frame shows no robot, and
//! depth and segmentation agree with the geometry.

mod common;

use mujoco_rs::prelude::*;
use sim_workers::{Env, Level, Split};

const SIZE: u32 = 96;

fn robot_root(env: &Env) -> usize {
    env.model().name_to_id(MjtObjBase::mjOBJ_BODY, "robot").expect("robot body")
}

fn robot_pixels(env: &Env, geoms: &[i32]) -> usize {
    let root = robot_root(env);
    let (bodyid, rootid) = (env.model().geom_bodyid(), env.model().body_rootid());
    geoms.iter().filter(|&&g| g >= 0 && rootid[bodyid[g as usize] as usize] as usize == root).count()
}

/// Camera-frame coordinates (x right, y up, z backwards) of a world point.
fn to_camera(env: &Env, p: [f64; 3]) -> [f64; 3] {
    let cam = env.model().name_to_id(MjtObjBase::mjOBJ_CAMERA, "front").expect("camera");
    let c = env.data().cam_xpos()[cam];
    let r = env.data().cam_xmat()[cam];
    let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
    [0, 1, 2].map(|j| d[0] * r[j] + d[1] * r[3 + j] + d[2] * r[6 + j])
}

fn project(env: &Env, p: [f64; 3]) -> (u32, u32, f64) {
    let q = to_camera(env, p);
    let f = f64::from(SIZE) / 2.0 / (sim_workers::scene::CAMERA_FOVY_DEG.to_radians() / 2.0).tan();
    let u = f64::from(SIZE) / 2.0 + f * q[0] / -q[2];
    let v = f64::from(SIZE) / 2.0 - f * q[1] / -q[2];
    (u as u32, v as u32, -q[2])
}

#[test]
fn frames_differ_between_tasks_and_show_the_scene() {
    let suite = common::suite();
    let mut a = common::env(&suite, "pick_block", Split::Train, 5);
    let mut b = common::env(&suite, "wipe_spill", Split::Eval(Level::MTG), 5);
    let mut r = common::renderer(&a, SIZE);
    let fa = r.render(a.data_mut()).expect("render");
    r.prepare(b.model()).expect("prepare");
    let fb = r.render(b.data_mut()).expect("render");
    assert_eq!(fa.rgb.len(), (SIZE * SIZE * 3) as usize);
    let differing = fa.rgb.chunks(3).zip(fb.rgb.chunks(3)).filter(|(x, y)| x != y).count();
    assert!(differing > 200, "only {differing} pixels differ between two tasks' scenes");
    let distinct: std::collections::BTreeSet<&[u8]> = fa.rgb.chunks(3).collect();
    assert!(distinct.len() > 50, "a blank-looking frame: {} distinct colours", distinct.len());
}

#[test]
fn first_frame_shows_no_robot_and_later_frames_do() {
    let suite = common::suite();
    for (task, split) in
        [("open_drawer", Split::Train), ("pick_mug", Split::Eval(Level::OTG)), ("close_door", Split::Eval(Level::MTG))]
    {
        let mut env = common::env(&suite, task, split, 11);
        let mut r = common::renderer(&env, SIZE);
        let first = r.render_depth_seg(env.data_mut()).expect("render");
        assert_eq!(robot_pixels(&env, &first.geom), 0, "{task}: the first frame shows the robot");
        env.unstow().expect("unstow");
        let ready = r.render_depth_seg(env.data_mut()).expect("render");
        assert!(robot_pixels(&env, &ready.geom) > 20, "{task}: the unstowed arm should be in view");
    }
}

#[test]
fn segmentation_and_depth_agree_with_the_geometry() {
    let suite = common::suite();
    let mut table_checked = 0;
    for seed in 0..4 {
        let mut env = common::env(&suite, "pick_can", Split::Train, seed);
        let mut r = common::renderer(&env, SIZE);
        let ds = r.render_depth_seg(env.data_mut()).expect("render");
        let target = env.spec().target.expect("target");
        let (p, _) = env.object_pose(target).expect("pose");
        let body =
            env.model().name_to_id(MjtObjBase::mjOBJ_BODY, &env.spec().objects[target].body_name()).expect("body");
        let (u, v, z) = project(&env, p);
        let i = (v * SIZE + u) as usize;
        let g = ds.geom[i];
        assert!(
            g >= 0 && env.model().geom_bodyid()[g as usize] as usize == body,
            "seed {seed}: pixel ({u},{v}) shows geom {g}, not the can"
        );
        let d = f64::from(ds.depth_m[i]);
        assert!(
            d <= z + 1e-3 && d >= z - 0.06,
            "seed {seed}: depth {d:.4} m at the can's centre, whose camera depth is {z:.4}"
        );

        // A bare table point: depth is the camera-axis distance to the plane z = 0.
        let probe = [0.0, -0.25, 0.0];
        let (u, v, z) = project(&env, probe);
        let i = (v * SIZE + u) as usize;
        let table = env.model().name_to_id(MjtObjBase::mjOBJ_GEOM, "table").expect("table") as i32;
        // An object may stand on the probe point; the check runs where the table shows.
        if ds.geom[i] == table {
            assert!((f64::from(ds.depth_m[i]) - z).abs() < 0.01, "table depth {} vs {z}", ds.depth_m[i]);
            table_checked += 1;
        }
    }
    assert!(table_checked >= 2, "the bare-table probe showed the table in {table_checked} of 4 scenes");
}

/// What [`render_scenes`] keeps of a scene: the first frame, then the RGB, depth and
/// segmentation after unstowing.
type SceneViews = (Vec<u8>, Vec<u8>, Vec<f32>, Vec<i32>);

/// Renders a list of scenes as a datagen or eval thread does, with two renderers on the
/// thread (the robot camera's and the video generator's): each scene's first frame, then
/// after unstowing the arm its RGB, depth and segmentation.
fn render_scenes(suite: &sim_workers::Suite, scenes: &[(&str, u64)]) -> Vec<SceneViews> {
    let (mut first, mut later): (Option<sim_workers::Renderer>, Option<sim_workers::Renderer>) = (None, None);
    let mut out = Vec::new();
    for &(task, seed) in scenes {
        let mut env = common::env(suite, task, common::split_of(suite, task), seed);
        let ready = |slot: &mut Option<sim_workers::Renderer>, env: &Env| match slot {
            Some(r) => r.prepare(env.model()).expect("prepare"),
            None => *slot = Some(common::renderer(env, 64)),
        };
        ready(&mut first, &env);
        let a = first.as_mut().expect("renderer").render(env.data_mut()).expect("render").rgb;
        env.unstow().expect("unstow");
        ready(&mut later, &env);
        let r = later.as_mut().expect("renderer");
        let b = r.render(env.data_mut()).expect("render").rgb;
        let ds = r.render_depth_seg(env.data_mut()).expect("depth");
        out.push((a, b, ds.depth_m, ds.geom));
    }
    out
}

/// Renderers on two threads at once (a datagen or eval worker's threads) give the frames
/// one thread gives, and the driver survives it: before renderers took turns in the GL
/// driver, Mesa's software driver crashed (SIGSEGV) in about 1 in 4 runs of 128 datagen
/// pairs on two threads.
#[test]
fn renderers_on_two_threads_at_once_give_the_frames_one_thread_gives() {
    let suite = common::suite();
    let tasks = ["open_drawer", "pick_block", "wipe_spill", "press_button"];
    let scenes: Vec<(&str, u64)> = (0..24u64).map(|i| (tasks[i as usize % tasks.len()], 300 + i)).collect();
    let alone = render_scenes(&suite, &scenes);
    let together: Vec<_> = std::thread::scope(|s| {
        let threads: Vec<_> = (0..2).map(|_| s.spawn(|| render_scenes(&suite, &scenes))).collect();
        threads.into_iter().map(|t| t.join().expect("a rendering thread panicked")).collect()
    });
    for (n, frames) in together.iter().enumerate() {
        for (i, (got, want)) in frames.iter().zip(&alone).enumerate() {
            assert!(got == want, "thread {n}, scene {i} ({:?}): frames differ from one thread's", scenes[i]);
        }
        assert_eq!(frames.len(), alone.len());
    }
}
