//! A synthetic reaching task for tests and benchmarks, independent of the simulator: a
//! "gripper" square moves towards a target that only the human video (a "hand" square
//! reaching it) or the instruction reveals, so a policy must read its conditioning to act.
//! Its tracks are the squares' exact positions.

use protocol::rng::SimRng;
use protocol::{ActionDim, ActionSpace};

use crate::data::{Demo, Image, TrackSet, TrainSet};

/// The action space of the synthetic task: per-step moves in image units.
pub fn action_space() -> ActionSpace {
    ActionSpace {
        dims: vec![
            ActionDim { name: "dx".into(), low: -0.2, high: 0.2 },
            ActionDim { name: "dy".into(), low: -0.2, high: 0.2 },
        ],
        bins: 256,
    }
}

fn draw_square(img: &mut Image, centre: [f32; 2], half: f32, rgb: [u8; 3]) {
    let s = img.width as f32;
    let (cx, cy) = (centre[0] * s, centre[1] * s);
    let h = half * s;
    let (x0, x1) = ((cx - h).max(0.0) as usize, ((cx + h).ceil() as usize).min(img.width));
    let (y0, y1) = ((cy - h).max(0.0) as usize, ((cy + h).ceil() as usize).min(img.height));
    for y in y0..y1 {
        for x in x0..x1 {
            let i = (y * img.width + x) * 3;
            img.rgb[i..i + 3].copy_from_slice(&rgb);
        }
    }
}

fn scene(size: usize, at: [f32; 2], target: [f32; 2], colour: [u8; 3]) -> Image {
    let mut img = Image { width: size, height: size, rgb: vec![40; size * size * 3] };
    draw_square(&mut img, target, 0.06, [60, 200, 60]);
    draw_square(&mut img, at, 0.05, colour);
    img
}

fn track(points: &[[f32; 2]]) -> TrackSet {
    TrackSet { frames: points.len(), points: 1, xy: points.to_vec(), visible: vec![true; points.len()] }
}

/// `n` demos at `size x size`, each `steps` long, from `seed`.
pub fn demos(n: usize, size: usize, steps: usize, seed: u64) -> TrainSet {
    let space = action_space();
    let mut rng = SimRng::new(seed, "synthetic-demos");
    let corners = [("left", "top"), ("right", "top"), ("left", "bottom"), ("right", "bottom")];
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let corner = rng.index(4);
        let target = [
            if corner.is_multiple_of(2) { 0.25 } else { 0.75 } + rng.uniform(-0.05, 0.05) as f32,
            if corner < 2 { 0.25 } else { 0.75 } + rng.uniform(-0.05, 0.05) as f32,
        ];
        let start = [rng.uniform(0.4, 0.6) as f32, rng.uniform(0.4, 0.6) as f32];
        let mut pos = start;
        let (mut frames, mut actions, mut gripper, mut terminate, mut path) = (vec![], vec![], vec![], vec![], vec![]);
        for t in 0..steps {
            frames.push(scene(size, pos, target, [200, 80, 80]));
            path.push(pos);
            let step = [(target[0] - pos[0]) * 0.4, (target[1] - pos[1]) * 0.4];
            let delta = [f64::from(step[0]), f64::from(step[1])];
            actions.push(space.encode(&delta).unwrap_or_else(|_| vec![128, 128]));
            let near = (target[0] - pos[0]).abs() + (target[1] - pos[1]).abs() < 0.08;
            gripper.push(near);
            terminate.push(t + 1 == steps);
            pos = [pos[0] + step[0], pos[1] + step[1]];
        }
        frames.push(scene(size, pos, target, [200, 80, 80]));
        path.push(pos);
        // The human video: a skin-coloured square reaching the same target, faster.
        let vsteps = steps.div_ceil(2) + 1;
        let (mut video, mut vpath) = (vec![], vec![]);
        let mut hp = start;
        for _ in 0..vsteps {
            video.push(scene(size, hp, target, [230, 180, 140]));
            vpath.push(hp);
            hp = [hp[0] + (target[0] - hp[0]) * 0.6, hp[1] + (target[1] - hp[1]) * 0.6];
        }
        let (h, v) = corners[corner];
        out.push(Demo {
            source: if i % 4 == 3 { "teleop".into() } else { "expert".into() },
            instruction: format!("reach the {v} {h} corner"),
            frames,
            actions,
            gripper,
            terminate,
            video,
            tau_g: track(&vpath),
            tau_r: track(&path),
        });
    }
    let vocabulary =
        ["reach", "the", "corner", "left", "right", "top", "bottom"].iter().map(|s| s.to_string()).collect();
    TrainSet { demos: out, action_space: space, vocabulary, identity: format!("synthetic:{n}x{steps}@{size}/{seed}") }
}
