//! Operators that produce demonstrations: the scripted expert (waypoints through the IK
//! controller, with privileged access to the simulator state) and the noisier "teleop"
//! operator used for co-training data.

use protocol::Action;

use crate::env::Env;
use crate::rng::SimRng;
use crate::scene;

/// Something that picks the next action from the environment.
pub trait Operator {
    /// The action for the current state.
    fn act(&mut self, env: &Env) -> Action;
}

/// Replays the actions of a recorded episode, then asks to terminate.
pub struct Replay {
    actions: Vec<crate::episode::RecordedAction>,
    next: usize,
}

impl Replay {
    /// A replay of `actions`.
    pub fn new(actions: &[crate::episode::RecordedAction]) -> Self {
        Replay { actions: actions.to_vec(), next: 0 }
    }
}

impl Operator for Replay {
    fn act(&mut self, _: &Env) -> Action {
        let a = self.actions.get(self.next);
        self.next += 1;
        match a {
            Some(a) => Action { delta: a.delta.clone(), gripper_closed: a.gripper_closed, terminate: a.terminate },
            None => {
                let dims = self.actions.first().map(|a| a.delta.len()).unwrap_or(0);
                Action { delta: vec![0.0; dims], gripper_closed: false, terminate: true }
            }
        }
    }
}

/// Which demonstrator records an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OperatorKind {
    /// The scripted expert.
    Expert,
    /// The noisy, corrective teleoperator.
    Teleop,
}

impl From<protocol::stage::Operator> for OperatorKind {
    fn from(op: protocol::stage::Operator) -> Self {
        match op {
            protocol::stage::Operator::Expert => OperatorKind::Expert,
            protocol::stage::Operator::Teleop => OperatorKind::Teleop,
        }
    }
}

impl OperatorKind {
    /// Builds the operator for one episode.
    pub fn build(self, seed: u64) -> Box<dyn Operator> {
        match self {
            OperatorKind::Expert => Box::new(Expert::new()),
            OperatorKind::Teleop => Box::new(Teleop::new(seed)),
        }
    }

    /// The operator's name.
    pub fn as_str(self) -> &'static str {
        match self {
            OperatorKind::Expert => "expert",
            OperatorKind::Teleop => "teleop",
        }
    }
}

pub use crate::plan::Waypoint;

/// Plans the waypoints that solve the episode's task from its current state.
pub fn plan(env: &Env) -> Vec<Waypoint> {
    crate::plan::plan_of(env.spec(), env.fixture_state(), target_pose(env))
}

/// Where the task's motion starts ([`crate::plan::start_point_of`]) in `env`'s state.
pub fn start_point(env: &Env) -> Option<[f64; 3]> {
    crate::plan::start_point_of(env.spec(), env.fixture_state(), target_pose(env))
}

/// The pose of the task's object in `env`, if it has one.
fn target_pose(env: &Env) -> Option<([f64; 3], [f64; 4])> {
    env.spec().target.and_then(|i| env.object_pose(i))
}

/// The scripted expert: follows its plan through the end-effector action space.
#[derive(Debug, Default)]
pub struct Expert {
    plan: Option<Vec<Waypoint>>,
    index: usize,
    held: u32,
}

impl Expert {
    /// A new expert; it plans on its first action.
    pub fn new() -> Self {
        Self::default()
    }

    /// The current waypoint, advancing past reached ones.
    fn current(&mut self, env: &Env) -> Option<Waypoint> {
        let plan = self.plan.get_or_insert_with(|| plan(env));
        let (target, target_yaw) = env.target();
        let (ee, _) = env.ee_pose();
        while let Some(w) = plan.get(self.index) {
            // The command must be at the waypoint (within what a noisy operator manages)
            // and the arm must have followed it.
            let commanded = scene::dist(&target, &w.pos) < 0.006 && (target_yaw - w.yaw).abs() < 0.08;
            let reached = commanded && scene::dist(&ee, &w.pos) < w.tol;
            if reached && self.held >= w.hold {
                self.index += 1;
                self.held = 0;
                continue;
            }
            if reached {
                self.held += 1;
            }
            return Some(*w);
        }
        plan.last().copied()
    }
}

fn toward(env: &Env, w: &Waypoint) -> Vec<f64> {
    let (t, yaw) = env.target();
    vec![w.pos[0] - t[0], w.pos[1] - t[1], w.pos[2] - t[2], w.yaw - yaw]
}

impl Operator for Expert {
    fn act(&mut self, env: &Env) -> Action {
        match self.current(env) {
            Some(w) => Action { delta: toward(env, &w), gripper_closed: w.closed, terminate: false },
            None => Action { delta: vec![0.0; 4], gripper_closed: false, terminate: true },
        }
    }
}

/// A human-like teleoperator: the expert's intent, executed with noisy deltas, pauses,
/// overshoots that it then corrects, and its own random stream.
#[derive(Debug)]
pub struct Teleop {
    expert: Expert,
    rng: SimRng,
}

impl Teleop {
    /// A teleoperator whose noise is drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        Teleop { expert: Expert::new(), rng: SimRng::new(seed, "teleop") }
    }
}

impl Operator for Teleop {
    fn act(&mut self, env: &Env) -> Action {
        let mut a = self.expert.act(env);
        if a.terminate {
            return a;
        }
        if self.rng.chance(0.08) {
            // Hesitation: the operator holds still for a step.
            a.delta = vec![0.0; a.delta.len()];
            return a;
        }
        // Big moves are fast and sloppy (noise and overshoot grow with the move), fine
        // corrections near the goal are careful: the operator corrects its own errors.
        let overshoot = if self.rng.chance(0.2) { self.rng.uniform(1.1, 1.4) } else { 1.0 };
        for (k, d) in a.delta.iter_mut().enumerate() {
            let floor = if k < 3 { 0.0015 } else { 0.01 };
            let sigma = 0.15 * d.abs() + floor;
            *d = *d * overshoot + sigma * self.rng.normal();
        }
        a
    }
}
