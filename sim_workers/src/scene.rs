//! Scene sampling and the tabletop MJCF.
//!
//! A scene is a pure function of (suite, task, split, seed): [`SceneSpec::sample`] draws
//! every random choice into a plain value, and [`SceneSpec::to_mjcf`] writes it as MJCF
//! text. The same inputs give the same text, hence the same initial state bit for bit.
//! Every scene has the same structure (the same bodies, geoms and textures, with different
//! numbers), so one renderer serves every episode without re-creating its GL resources.

use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::rng::SimRng;
use crate::suite::{Family, InstanceSet, Shape, Split, Suite, Task};
pub use crate::suite::{TRACE_HEIGHTS, TRACE_MAX_POINTS};

mod draw;
mod mjcf;

pub use mjcf::HUMAN_PARK;

/// Where the robot stands: at the near right corner of the table, beside and below the
/// camera, so that its arm reaches in from the side instead of rising through the view.
pub const ROBOT_BASE: [f64; 3] = [0.3, -0.56, 0.0];
/// The front camera: on the robot's head, looking over the table.
pub const CAMERA_POS: [f64; 3] = [0.0, -0.62, 0.75];
/// The camera's vertical field of view, degrees.
pub const CAMERA_FOVY_DEG: f64 = 45.0;
/// Half the side of the square target mat.
pub const MAT_HALF: f64 = 0.06;
/// The spill is a grid of this many cells (columns, rows).
pub const SPILL_CELLS: (usize, usize) = (4, 3);
/// The size of one spill cell, metres.
pub const SPILL_CELL: (f64, f64) = (0.032, 0.028);
/// Finger travel: each finger opens this far from the centre.
pub const FINGER_OPEN: f64 = 0.04;
/// How far the drawer slides out at most.
pub const DRAWER_TRAVEL: f64 = 0.13;
/// How far the door swings at most, radians.
pub const DOOR_TRAVEL: f64 = 1.9;
/// How far the button can be pushed in.
pub const BUTTON_TRAVEL: f64 = 0.012;
/// Half the drawer unit's width (x).
pub const DRAWER_HALF_WIDTH: f64 = 0.11;
/// The cabinet and the drawer unit are this deep (y) and their front faces sit at `y - DEPTH/2`.
pub const FIXTURE_DEPTH: f64 = 0.14;
/// Width of the door (x), hinge to free edge.
pub const DOOR_WIDTH: f64 = 0.18;
/// The handles stand this far in front of the door and the drawer.
pub const HANDLE_STANDOFF: f64 = 0.06;
/// Scene draws tried before a crowded scene distribution is reported.
const MAX_ATTEMPTS: u32 = 32;
/// Points along a push lane, as fractions of the push, that must be free.
const LANE_STOPS: [f64; 7] = [-0.6, -0.3, 0.25, 0.5, 0.75, 1.0, 0.0];
/// Where unused objects are parked, out of the camera's view.
const PARK_X: f64 = 1.4;
const FLOOR_Z: f64 = -0.75;

/// One free object of the scene (one slot per shape, and a second where the scene can hold
/// a target's twin).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacedObject {
    /// The object type's name in the suite (`block`, `can`, ...).
    pub type_name: String,
    /// Its shape.
    pub shape: Shape,
    /// Colour name from the suite.
    pub color: String,
    /// RGB of that colour.
    pub rgb: [f64; 3],
    /// Size multiplier.
    pub scale: f64,
    /// Whether it stands on the table (otherwise it is parked out of view).
    pub on_table: bool,
    /// Initial position of its centre.
    pub pos: [f64; 3],
    /// Initial rotation about the vertical axis, radians.
    pub yaw: f64,
    /// Whether it is the second object of its shape (a target's twin, see
    /// [`SceneDist::twins`](crate::suite::SceneDist::twins)); absent from scenes without one.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub twin: bool,
}

impl PlacedObject {
    /// The body name of this object in the MJCF.
    pub fn body_name(&self) -> String {
        format!("obj_{}", self.mjcf_key())
    }

    /// The name of its material (its colour) in the MJCF.
    pub fn material_name(&self) -> String {
        format!("mat_{}", self.mjcf_key())
    }

    /// What its MJCF names are made of: its shape's key, and `_twin` for a target's twin.
    fn mjcf_key(&self) -> String {
        format!("{}{}", shape_key(self.shape), if self.twin { "_twin" } else { "" })
    }

    /// Half height of the object (its centre's height above the table when resting).
    pub fn half_height(&self) -> f64 {
        nominal_half_height(self.shape) * self.scale
    }

    /// Footprint radius used to keep objects apart.
    pub fn footprint(&self) -> f64 {
        footprint(self.shape) * self.scale
    }
}

/// The positions of the fixtures and their initial states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fixtures {
    /// Centre of the drawer unit on the table.
    pub drawer: [f64; 2],
    /// Initial opening of the drawer, metres.
    pub drawer_open: f64,
    /// Centre of the cabinet with the door.
    pub cabinet: [f64; 2],
    /// Initial opening of the door, radians.
    pub door_open: f64,
    /// Centre of the button's base.
    pub button: [f64; 2],
}

/// Everything random about one episode's scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSpec {
    /// Suite name and version the scene was drawn from.
    pub suite: String,
    /// Suite version.
    pub suite_version: u32,
    /// The task.
    pub task: String,
    /// The language instruction, with the object's colour filled in.
    pub instruction: String,
    /// The task's motion family.
    pub family: Family,
    /// The split or level.
    pub split: Split,
    /// The seed.
    pub seed: u64,
    /// One object per shape; `target` indexes the manipulated one.
    pub objects: Vec<PlacedObject>,
    /// Index into `objects` of the manipulated free object, if the task has one.
    pub target: Option<usize>,
    /// Centre of the green mat.
    pub mat: [f64; 2],
    /// Centre of the spill (wipe tasks), otherwise `None` (hidden).
    pub spill: Option<[f64; 2]>,
    /// The fixtures.
    pub fixtures: Fixtures,
    /// Key light intensity.
    pub light: f64,
    /// Key light position.
    pub light_pos: [f64; 3],
    /// The table's two checker colours (equal when the table is plain).
    pub table_rgb: [[f64; 3]; 2],
    /// Physics step, seconds.
    pub timestep: f64,
    /// The points the grip centre must pass through, in order (trace tasks); empty
    /// otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub path: Vec<[f64; 3]>,
    /// Where the scene starts when it continues an earlier episode (a chain's later step);
    /// `None` for a scene as drawn.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<SceneState>,
}

/// The state of the things on the table at some moment: what a chain's next step starts
/// from (see [`SceneSpec::continued`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneState {
    /// Position and orientation (w, x, y, z) of every free object, in `objects` order.
    pub objects: Vec<([f64; 3], [f64; 4])>,
    /// The drawer's opening, metres.
    pub drawer: f64,
    /// The door's angle, radians.
    pub door: f64,
    /// The button's depression, metres.
    pub button: f64,
    /// Which spill cells are wiped already.
    pub wiped: Vec<bool>,
}

fn shape_key(s: Shape) -> &'static str {
    match s {
        Shape::Box => "block",
        Shape::Cylinder => "can",
        Shape::Mug => "mug",
        Shape::Bowl => "bowl",
        Shape::Sponge => "sponge",
    }
}

fn nominal_half_height(s: Shape) -> f64 {
    match s {
        Shape::Box => 0.022,
        Shape::Cylinder => 0.042,
        Shape::Mug => 0.04,
        Shape::Bowl => 0.02,
        Shape::Sponge => 0.016,
    }
}

fn footprint(s: Shape) -> f64 {
    match s {
        Shape::Box => 0.035,
        Shape::Cylinder => 0.035,
        Shape::Mug => 0.05,
        Shape::Bowl => 0.07,
        Shape::Sponge => 0.055,
    }
}

/// A disc on the table that must stay clear of others.
struct Disc {
    c: [f64; 2],
    r: f64,
}

fn clear(discs: &[Disc], c: [f64; 2], r: f64) -> bool {
    discs.iter().all(|d| (d.c[0] - c[0]).hypot(d.c[1] - c[1]) >= d.r + r)
}

/// How many points a trace task's path has, unless the task says (`path_points`).
pub const TRACE_POINTS: usize = 3;
/// How close the grip centre must come to each point of a trace path, metres.
pub const TRACE_TOLERANCE: f64 = 0.03;

/// The grip centre's height above the table where a touch ends (`on_table` trace tasks):
/// the closed fingertips, 2.5 cm below it, are then half a centimetre over the table.
pub const TOUCH_HEIGHT: f64 = 0.03;
/// How far a touch point stays from every object's footprint, metres: the palm, 11 cm wide,
/// passes over a can beside the point without meeting it.
pub const TOUCH_CLEARANCE: f64 = 0.06;

/// Draws an `on_table` trace task's points: on the free table at [`TOUCH_HEIGHT`], between
/// the fixtures (y from -17 to 27 cm), 9 cm or more from the button's centre (so no touch
/// lands on it; with the fixtures beside it, the nearest touches are in front of it), clear
/// of the objects by [`TOUCH_CLEARANCE`], of the drawer's and the door's sweeps and, for the
/// palm, of the sides of the drawer unit and the cabinet, each at least 8 cm from the one
/// before. None when the table has no room left.
fn touch_points(rng: &mut SimRng, f: &Fixtures, discs: &[Disc], points: usize) -> Option<Vec<[f64; 3]>> {
    let mut path: Vec<[f64; 3]> = Vec::with_capacity(points);
    for _ in 0..400 {
        if path.len() == points {
            break;
        }
        let c = [rng.uniform(-0.22, 0.22), rng.uniform(-0.17, 0.27)];
        let by_a_fixture = c[0].abs() > 0.1 && c[1] > 0.03;
        // The palm (11 by 4.4 cm at rest yaw) stays a centimetre off the sides of the
        // drawer unit and the cabinet wherever it could reach beside them.
        let beside = |front_y: f64| c[1] + 0.032 > front_y - FIXTURE_DEPTH / 2.0;
        let off_the_units = (!beside(f.drawer[1]) || c[0] <= f.drawer[0] - DRAWER_HALF_WIDTH - 0.065)
            && (!beside(f.cabinet[1]) || c[0] >= f.cabinet[0] + DOOR_WIDTH / 2.0 + 0.065);
        let p = [c[0], c[1], TOUCH_HEIGHT];
        if !by_a_fixture
            && off_the_units
            && clear(discs, c, TOUCH_CLEARANCE)
            && outside_fixture_sweeps(f, c, 0.02)
            && path.last().is_none_or(|q| dist(&p, q) >= 0.08)
        {
            path.push(p);
        }
    }
    (path.len() == points).then_some(path)
}

/// Draws a trace task's path: points 7-18 cm above the table (over the button; a distractor
/// can, up to 9 cm tall, may be in the way, which the expert's 199 of 200 train scenes
/// include), or all at the task's `height`, in front of the drawer and the cabinet (clear of
/// their handles) and between them up to the button, each at least 8 cm from the one before,
/// so that every path is a motion of its own. (A fixed height still draws each point's
/// height, so that `trace_path`'s scenes are what they were before heights could be fixed.)
fn trace_path(rng: &mut SimRng, height: Option<f64>, points: usize) -> Vec<[f64; 3]> {
    let mut path: Vec<[f64; 3]> = Vec::with_capacity(points);
    while path.len() < points {
        let mut p = [rng.uniform(-0.22, 0.22), rng.uniform(-0.17, 0.18), rng.uniform(TRACE_HEIGHTS.0, TRACE_HEIGHTS.1)];
        if let Some(h) = height {
            p[2] = h;
        }
        let by_a_fixture = p[0].abs() > 0.1 && p[1] > 0.03;
        if !by_a_fixture && path.last().is_none_or(|q| dist(&p, q) >= 0.08) {
            path.push(p);
        }
    }
    path
}

/// Keeps objects out of the places the drawer and the door sweep when they open.
fn outside_fixture_sweeps(f: &Fixtures, c: [f64; 2], r: f64) -> bool {
    let drawer_front = f.drawer[1] - FIXTURE_DEPTH / 2.0;
    let in_drawer = c[0] + r > f.drawer[0] - DRAWER_HALF_WIDTH
        && c[0] - r < f.drawer[0] + DRAWER_HALF_WIDTH
        && c[1] + r > drawer_front - DRAWER_TRAVEL - HANDLE_STANDOFF - 0.01;
    let hinge = [f.cabinet[0] - DOOR_WIDTH / 2.0, f.cabinet[1] - FIXTURE_DEPTH / 2.0];
    let in_door = (c[0] - hinge[0]).hypot(c[1] - hinge[1]) < DOOR_WIDTH + HANDLE_STANDOFF + 0.02 + r;
    let in_button = (c[0] - f.button[0]).hypot(c[1] - f.button[1]) < 0.07 + r;
    !(in_drawer || in_door || in_button)
}

impl SceneSpec {
    /// Draws the scene of `task` in `split` for `seed`. A draw whose objects do not fit is
    /// drawn again from the same seed's stream, so the result stays a function of the seed.
    pub fn sample(suite: &Suite, task_name: &str, split: Split, seed: u64) -> Result<Self, SimError> {
        Self::sample_with(suite, task_name, &[], split, seed)
    }

    /// Draws the scene of a chain of tasks (a long-horizon activity): the scene of its first
    /// step, with the objects (and the spill) of every later step on the table too. The
    /// fixtures start as the first step needs them; later steps start from where the
    /// earlier ones left things ([`SceneSpec::continued`]).
    pub fn sample_chain(suite: &Suite, steps: &[String], split: Split, seed: u64) -> Result<Self, SimError> {
        let Some((first, rest)) = steps.split_first() else {
            return Err(SimError::Suite {
                origin: suite.name.clone(),
                message: "a chain needs at least one step".into(),
            });
        };
        let mut also = Vec::with_capacity(rest.len());
        for name in rest {
            suite.check_membership(name, split)?;
            also.push(suite.task_or_err(name)?);
        }
        Self::sample_with(suite, first, &also, split, seed)
    }

    fn sample_with(suite: &Suite, task_name: &str, also: &[&Task], split: Split, seed: u64) -> Result<Self, SimError> {
        let mut last = None;
        for attempt in 0..MAX_ATTEMPTS {
            match Self::sample_attempt(suite, task_name, also, split, seed, attempt) {
                Err(e @ SimError::NoRoom { .. }) => last = Some(e),
                other => return other,
            }
        }
        Err(last.unwrap_or(SimError::BadSeeds(seed.to_string())))
    }

    /// The scene of the next step of a chain: the same table, now with `task_name` as its
    /// task, starting from `state` (where the previous step left things). The task's object
    /// must be on the table.
    pub fn continued(&self, suite: &Suite, task_name: &str, state: SceneState) -> Result<SceneSpec, SimError> {
        let task = suite.task_or_err(task_name)?;
        if state.objects.len() != self.objects.len() {
            return Err(SimError::Suite {
                origin: suite.name.clone(),
                message: format!(
                    "a scene state of {} objects cannot continue a scene of {}",
                    state.objects.len(),
                    self.objects.len()
                ),
            });
        }
        let target = match suite.object_type(task) {
            Some(_) => Some(
                self.objects.iter().position(|o| o.type_name == task.object && o.on_table).ok_or_else(|| {
                    SimError::Suite {
                        origin: suite.name.clone(),
                        message: format!(
                            "chain step `{}` needs a {} on the table, and scene {} seed {} has none; draw the chain's scene with SceneSpec::sample_chain",
                            task.name, task.object, self.task, self.seed
                        ),
                    }
                })?,
            ),
            None => None,
        };
        let phrase = match target {
            Some(i) => format!("{} {}", self.objects[i].color, self.objects[i].type_name),
            None => task.object.clone(),
        };
        let mut next = self.clone();
        next.task = task.name.clone();
        next.instruction = task.instruction.replace("{object}", &phrase);
        next.family = task.family;
        next.target = target;
        next.state = Some(state);
        Ok(next)
    }

    /// The manipulated free object, if any.
    pub fn target_object(&self) -> Option<&PlacedObject> {
        self.target.and_then(|i| self.objects.get(i))
    }

    /// Centres of the spill cells, row-major; empty when the scene has no spill.
    pub fn spill_cells(&self) -> Vec<[f64; 2]> {
        let Some(c) = self.spill else { return Vec::new() };
        let (nx, ny) = SPILL_CELLS;
        let mut out = Vec::with_capacity(nx * ny);
        for r in 0..ny {
            for k in 0..nx {
                out.push([
                    c[0] + (k as f64 - (nx as f64 - 1.0) / 2.0) * SPILL_CELL.0,
                    c[1] + (r as f64 - (ny as f64 - 1.0) / 2.0) * SPILL_CELL.1,
                ]);
            }
        }
        out
    }
}

/// The distance between two points, metres.
pub(crate) fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn push_lane(task: &Task) -> Option<[f64; 2]> {
    if task.family != Family::Push {
        return None;
    }
    Some([push_direction(&task.instruction) * 0.14, 0.0])
}

/// The push direction of a push task (+1 right, -1 left).
pub fn push_direction(instruction: &str) -> f64 {
    if instruction.contains("right") { 1.0 } else { -1.0 }
}
