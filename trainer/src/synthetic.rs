//! A synthetic reaching task for tests and benchmarks, independent of the simulator: a
//! "gripper" square moves towards a target that only the human video (a "hand" square
//! reaching it) or the instruction reveals, so a policy must read its conditioning to act.
//! Its tracks are the squares' exact positions.

use protocol::rng::SimRng;
use protocol::{ActionDim, ActionSpace};
use serde::{Deserialize, Serialize};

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

fn scene(size: usize, at: [f32; 2], target: Option<[f32; 2]>, colour: [u8; 3]) -> Image {
    let mut img = Image { width: size, height: size, rgb: vec![40; size * size * 3] };
    if let Some(target) = target {
        draw_square(&mut img, target, 0.06, [60, 200, 60]);
    }
    draw_square(&mut img, at, 0.05, colour);
    img
}

fn track(points: &[[f32; 2]]) -> TrackSet {
    TrackSet {
        frames: points.len(),
        points: 1,
        xy: points.to_vec(),
        visible: vec![true; points.len()],
        query_frames: Vec::new(),
    }
}

/// `n` demos at `size x size`, each `steps` long, from `seed`: the target is drawn in the
/// scene and named by the instruction's corner.
pub fn demos(n: usize, size: usize, steps: usize, seed: u64) -> TrainSet {
    build(n, size, steps, seed, false, Targets::Corners)
}

/// Where the demos' targets lie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Targets {
    /// Near one of the four corners (within 0.05 of (0.25 or 0.75, 0.25 or 0.75)): a choice
    /// among four.
    #[default]
    Corners,
    /// Anywhere in [0.15, 0.85] squared: a point to read, as a trace task's are.
    Anywhere,
}

/// As [`demos`], but only the video shows the target: the scene has no target square and
/// every instruction is "reach where the hand goes". Before the first step a policy that does
/// not read where the video's hand goes can only guess among the four corners; after it the
/// gripper's own motion (40% of the way each step) says where the target is.
pub fn follow_demos(n: usize, size: usize, steps: usize, seed: u64) -> TrainSet {
    build(n, size, steps, seed, true, Targets::Corners)
}

/// As [`follow_demos`], with the targets drawn as `targets` says.
pub fn follow_demos_with(n: usize, size: usize, steps: usize, seed: u64, targets: Targets) -> TrainSet {
    build(n, size, steps, seed, true, targets)
}

fn build(n: usize, size: usize, steps: usize, seed: u64, follow: bool, targets: Targets) -> TrainSet {
    let space = action_space();
    let mut rng = SimRng::new(seed, "synthetic-demos");
    let corners = [("left", "top"), ("right", "top"), ("left", "bottom"), ("right", "bottom")];
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let corner = rng.index(4);
        let target = match targets {
            Targets::Corners => [
                if corner.is_multiple_of(2) { 0.25 } else { 0.75 } + rng.uniform(-0.05, 0.05) as f32,
                if corner < 2 { 0.25 } else { 0.75 } + rng.uniform(-0.05, 0.05) as f32,
            ],
            Targets::Anywhere => [rng.uniform(0.15, 0.85) as f32, rng.uniform(0.15, 0.85) as f32],
        };
        let start = [rng.uniform(0.4, 0.6) as f32, rng.uniform(0.4, 0.6) as f32];
        let shown = (!follow).then_some(target);
        let mut pos = start;
        let (mut frames, mut actions, mut gripper, mut terminate, mut path) = (vec![], vec![], vec![], vec![], vec![]);
        for t in 0..steps {
            frames.push(scene(size, pos, shown, [200, 80, 80]));
            path.push(pos);
            let step = [(target[0] - pos[0]) * 0.4, (target[1] - pos[1]) * 0.4];
            let delta = [f64::from(step[0]), f64::from(step[1])];
            actions.push(space.encode(&delta).unwrap_or_else(|_| vec![128, 128]));
            let near = (target[0] - pos[0]).abs() + (target[1] - pos[1]).abs() < 0.08;
            gripper.push(near);
            terminate.push(t + 1 == steps);
            pos = [pos[0] + step[0], pos[1] + step[1]];
        }
        frames.push(scene(size, pos, shown, [200, 80, 80]));
        path.push(pos);
        // The human video: a skin-coloured square reaching the same target, faster.
        let vsteps = steps.div_ceil(2) + 1;
        let (mut video, mut vpath) = (vec![], vec![]);
        let mut hp = start;
        for _ in 0..vsteps {
            video.push(scene(size, hp, shown, [230, 180, 140]));
            vpath.push(hp);
            hp = [hp[0] + (target[0] - hp[0]) * 0.6, hp[1] + (target[1] - hp[1]) * 0.6];
        }
        let (h, v) = corners[corner];
        out.push(Demo {
            source: if i % 4 == 3 { "teleop".into() } else { "expert".into() },
            instruction: if follow { "reach where the hand goes".into() } else { format!("reach the {v} {h} corner") },
            frames,
            actions,
            gripper,
            terminate,
            video,
            tau_g: track(&vpath),
            tau_r: track(&path),
        });
    }
    let words: &[&str] = if follow {
        &["reach", "where", "the", "hand", "goes"]
    } else {
        &["reach", "the", "corner", "left", "right", "top", "bottom"]
    };
    let vocabulary = words.iter().map(|s| s.to_string()).collect();
    let kind = if follow { "synthetic-follow" } else { "synthetic" };
    TrainSet { demos: out, action_space: space, vocabulary, identity: format!("{kind}:{n}x{steps}@{size}/{seed}") }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn has(img: &Image, rgb: [u8; 3]) -> bool {
        img.rgb.chunks_exact(3).any(|px| px == rgb)
    }

    #[test]
    fn anywhere_targets_fill_the_square_and_corner_targets_stay_at_the_corners() {
        // Where the video's hand ends: the target, nearly (0.6 of the way each frame).
        let ends = |t: Targets| -> Vec<[f32; 2]> {
            follow_demos_with(64, 32, 8, 5, t).demos.iter().map(|d| *d.tau_g.xy.last().expect("track")).collect()
        };
        let central = |p: &[f32; 2]| (p[0] - 0.5).abs() < 0.15 && (p[1] - 0.5).abs() < 0.15;
        assert!(!ends(Targets::Corners).iter().any(central), "a corner target near the centre");
        assert!(ends(Targets::Anywhere).iter().filter(|p| central(p)).count() >= 3);
        assert_eq!(follow_demos_with(4, 32, 8, 5, Targets::Corners).demos, follow_demos(4, 32, 8, 5).demos);
    }

    #[test]
    fn only_the_video_shows_a_follow_demo_target() {
        let shown = demos(8, 32, 8, 3);
        let follow = follow_demos(8, 32, 8, 3);
        for (s, f) in shown.demos.iter().zip(&follow.demos) {
            // The same motion; the target square is in the first robot and video frames of
            // one, in no frame of the other, and its instruction names no corner.
            assert_eq!(s.actions, f.actions);
            assert!(has(&s.frames[0], [60, 200, 60]) && has(&s.video[0], [60, 200, 60]));
            assert!(!f.frames.iter().chain(&f.video).any(|i| has(i, [60, 200, 60])));
            assert_eq!(f.instruction, "reach where the hand goes");
            assert!(f.video.iter().all(|i| has(i, [230, 180, 140])), "the hand is in every video frame");
        }
        assert_ne!(shown.identity, follow.identity);
    }
}
