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
