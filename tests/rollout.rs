//! A rollout's end: the record of where the grip centre was when the episode ended (the
//! eval and chain records' `end_cm`). Here, not in `worker`'s unit tests, because this
//! crate's test binaries carry MuJoCo's rpath (`build.rs`).

use eval::rollout::{Actor, RolloutTiming, rollout};
use protocol::Action;
use sim_workers::{EndReason, RecordSettings, SceneSpec, Split, Suite};

/// Moves the grip down `dz` a step for `steps` steps, then terminates.
struct Descend {
    dz: f64,
    steps: u32,
    taken: u32,
}

impl Actor for Descend {
    fn act(&mut self, _history: &[trainer::Image]) -> Result<Vec<Action>, worker::ExecError> {
        self.taken += 1;
        Ok(vec![Action {
            delta: vec![0.0, 0.0, -self.dz, 0.0],
            gripper_closed: true,
            terminate: self.taken >= self.steps,
        }])
    }
}

#[test]
fn a_rollout_records_where_the_grip_ended() {
    let suite = Suite::builtin().expect("suite");
    let split = Split::parse("G").expect("level");
    let spec = SceneSpec::sample(&suite, "reach_any_height", split, 3).expect("scene");
    let mut actor = Descend { dz: 0.04, steps: 3, taken: 0 };
    let mut timing = RolloutTiming::default();
    let (end, env) = rollout(
        &suite,
        &spec,
        &mut actor,
        (16, 1),
        RecordSettings { width: 32, height: 32, ..Default::default() },
        None,
        None,
        None,
        &mut timing,
    )
    .expect("rollout");
    assert_eq!((end.reason, end.steps), (EndReason::Terminated, 3), "{end:?}");
    assert_eq!(end.end_m, env.ee_pose().0, "the position the episode ended in");
    // Where the actor sent the grip: 12 cm below the ready pose, within what the arm's
    // tracking leaves after a control step.
    let ready = sim_workers::env::READY_EE;
    let wanted = [ready[0], ready[1], ready[2] - 0.12];
    let off = end.end_m.iter().zip(wanted).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
    assert!(off < 0.015, "ended at {:?}, {off} m from {wanted:?}", end.end_m);
    assert_eq!(end.end_cm(), end.end_m.map(|m| m * 100.0));
}

/// Returns chunks of `chunk` actions that move the grip down, keeping every history it was
/// given.
struct Chunked {
    chunk: usize,
    seen: Vec<Vec<trainer::Image>>,
}

impl Actor for Chunked {
    fn act(&mut self, history: &[trainer::Image]) -> Result<Vec<Action>, worker::ExecError> {
        self.seen.push(history.to_vec());
        let last = self.seen.len() >= 3;
        Ok((0..self.chunk)
            .map(|i| Action {
                delta: vec![0.0, 0.0, -0.02, 0.0],
                gripper_closed: false,
                terminate: last && i + 1 == self.chunk,
            })
            .collect())
    }
}

#[test]
fn a_chunk_is_taken_whole_and_the_history_has_every_step() {
    let suite = Suite::builtin().expect("suite");
    let split = Split::parse("G").expect("level");
    let spec = SceneSpec::sample(&suite, "reach_any_height", split, 3).expect("scene");
    let mut actor = Chunked { chunk: 3, seen: Vec::new() };
    let (mut frames, mut actions) = (Vec::new(), Vec::new());
    let view = RecordSettings { width: 16, height: 16, ..Default::default() };
    let (end, _) = rollout(
        &suite,
        &spec,
        &mut actor,
        (16, 4),
        view,
        Some(&mut frames),
        Some(&mut actions),
        None,
        &mut RolloutTiming::default(),
    )
    .expect("rollout");
    assert_eq!((end.reason, end.steps), (EndReason::Terminated, 9), "{end:?}");
    assert_eq!(actions.len(), 9, "every action of the three chunks taken");
    assert_eq!(actor.seen.len(), 3, "the policy asked once a chunk");
    // A frame a step, as training's histories are consecutive steps: the policy's n-th call
    // sees the last four of the 3n + 1 frames rendered by then.
    assert_eq!(frames.len(), 9, "one frame before each step");
    let resized: Vec<trainer::Image> = frames.iter().map(|f| training::resize(f, 16).expect("resize")).collect();
    for (n, history) in actor.seen.iter().enumerate() {
        let upto = 3 * n + 1;
        let want = &resized[upto.saturating_sub(4)..upto];
        assert_eq!(history.len(), want.len(), "call {n}");
        assert!(
            history.iter().zip(want).all(|(a, b)| a.rgb == b.rgb),
            "call {n} saw other frames than the last steps'"
        );
    }
    assert_ne!(frames[0].rgb, frames[8].rgb, "the grip moved between the frames");
}
