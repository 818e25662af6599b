//! Scene sampling and the tabletop MJCF.
//!
//! A scene is a pure function of (suite, task, split, seed): [`SceneSpec::sample`] draws
//! every random choice into a plain value, and [`SceneSpec::to_mjcf`] writes it as MJCF
//! text. The same inputs give the same text, hence the same initial state bit for bit.
//! Every scene has the same structure (the same bodies, geoms and textures, with different
//! numbers), so one renderer serves every episode without re-creating its GL resources.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::rng::SimRng;
use crate::suite::{Family, InstanceSet, Shape, Split, Suite, Task};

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

/// One free object of the scene (one slot per shape).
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
}

impl PlacedObject {
    /// The body name of this object in the MJCF.
    pub fn body_name(&self) -> String {
        format!("obj_{}", shape_key(self.shape))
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
/// The most points a trace task may ask for.
pub const TRACE_MAX_POINTS: usize = 6;
/// How close the grip centre must come to each point of a trace path, metres.
pub const TRACE_TOLERANCE: f64 = 0.03;

/// The heights above the table a trace path's points are drawn from, metres.
pub const TRACE_HEIGHTS: (f64, f64) = (0.07, 0.18);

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
            && path.last().is_none_or(|q| crate::operator::dist(&p, q) >= 0.08)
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
        if !by_a_fixture && path.last().is_none_or(|q| crate::operator::dist(&p, q) >= 0.08) {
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

    fn sample_attempt(
        suite: &Suite,
        task_name: &str,
        also: &[&Task],
        split: Split,
        seed: u64,
        attempt: u32,
    ) -> Result<Self, SimError> {
        suite.check_membership(task_name, split)?;
        let task = suite.task_or_err(task_name)?;
        let draw = suite.draw(split);
        // Suite parsing guarantees the scene distribution exists.
        let dist = &suite.scenes[&draw.scene];
        // A chain's scene has a stream of its own; a single task's stream is unchanged.
        let chain: String = also.iter().map(|t| format!("+{}", t.name)).collect();
        let mut rng = SimRng::new(seed, &format!("scene/{}/{}{chain}/{}/{attempt}", suite.name, task.name, split));

        let j = dist.fixture_jitter;
        let jit = |rng: &mut SimRng| rng.uniform(-j, j);
        let fixtures = Fixtures {
            drawer: [0.25 + jit(&mut rng), 0.19 + jit(&mut rng)],
            drawer_open: if task.family == Family::SlideClose { rng.uniform(0.09, 0.12) } else { 0.0 },
            cabinet: [-0.25 + jit(&mut rng), 0.19 + jit(&mut rng)],
            door_open: if task.family == Family::HingeClose { rng.uniform(1.05, 1.35) } else { 0.0 },
            button: [0.0 + jit(&mut rng), 0.21 + jit(&mut rng) * 0.5],
        };

        // Which object types may appear as distractors: those of the split's own tasks, so
        // that the robot data never shows an object type that OTG reserves.
        let mut allowed: Vec<&str> =
            draw.tasks.iter().filter_map(|t| suite.task(t)).map(|t| t.object.as_str()).collect();
        allowed.extend(suite.train.tasks.iter().filter_map(|t| suite.task(t)).map(|t| t.object.as_str()));
        allowed.sort_unstable();
        allowed.dedup();

        let region = dist.object_region;
        let mut discs: Vec<Disc> = Vec::new();
        let place = |rng: &mut SimRng, discs: &mut Vec<Disc>, r: f64, lane: Option<[f64; 2]>| -> Option<[f64; 2]> {
            for _ in 0..400 {
                let c = [rng.uniform(region.x.low, region.x.high), rng.uniform(region.y.low, region.y.high)];
                if !clear(discs, c, r) || !outside_fixture_sweeps(&fixtures, c, r) {
                    continue;
                }
                if let Some(d) = lane {
                    // The push must end inside the region and sweep past nothing.
                    let end = [c[0] + d[0], c[1] + d[1]];
                    let inside = (region.x.low - 0.03..=region.x.high + 0.03).contains(&end[0]);
                    // From where the gripper comes down behind the object (f < 0) to the end.
                    let swept = LANE_STOPS.iter().all(|f| {
                        let p = [c[0] + d[0] * f, c[1] + d[1] * f];
                        clear(discs, p, r) && outside_fixture_sweeps(&fixtures, p, r)
                    });
                    if !(inside && swept) {
                        continue;
                    }
                    for f in LANE_STOPS {
                        discs.push(Disc { c: [c[0] + d[0] * f, c[1] + d[1] * f], r });
                    }
                }
                discs.push(Disc { c, r });
                return Some(c);
            }
            None
        };

        let mut objects: Vec<PlacedObject> = Vec::new();
        for (slot, shape) in Shape::ALL.iter().enumerate() {
            let Some((type_name, _)) = suite.objects.iter().find(|(_, o)| o.shape == *shape) else {
                return Err(SimError::Suite {
                    origin: suite.name.clone(),
                    message: format!("no object type has shape {shape:?}; the scene needs one of each"),
                });
            };
            objects.push(PlacedObject {
                type_name: type_name.clone(),
                shape: *shape,
                color: String::new(),
                rgb: [0.5; 3],
                scale: 1.0,
                on_table: false,
                pos: [PARK_X + 0.3 * slot as f64, 0.6, FLOOR_Z + nominal_half_height(*shape)],
                yaw: 0.0,
            });
        }

        let pick_instance = |rng: &mut SimRng, o: &mut PlacedObject, set: InstanceSet| {
            let inst = suite.objects[&o.type_name].instances(set);
            let color = &inst.colors[rng.index(inst.colors.len())];
            o.color = color.clone();
            o.rgb = suite.colors[color];
            o.scale = rng.uniform(inst.scale.low, inst.scale.high);
        };
        // Parked objects still get a (train) colour so the scene text is complete.
        for o in objects.iter_mut() {
            pick_instance(&mut rng, o, InstanceSet::Train);
        }

        let place_err = |what: &str| SimError::NoRoom {
            scene: draw.scene.clone(),
            task: task.name.clone(),
            seed,
            what: what.to_string(),
            attempts: MAX_ATTEMPTS,
        };

        // The target first (a push needs a free lane), then the spill and the mat.
        let target = match suite.object_type(task) {
            Some(_) => {
                let Some(idx) = objects.iter().position(|o| o.type_name == task.object) else {
                    return Err(place_err("object"));
                };
                pick_instance(&mut rng, &mut objects[idx], draw.instances);
                let lane = push_lane(task);
                let r = objects[idx].footprint();
                let c = place(&mut rng, &mut discs, r, lane).ok_or_else(|| place_err("object"))?;
                let o = &mut objects[idx];
                o.on_table = true;
                o.pos = [c[0], c[1], o.half_height()];
                o.yaw = rng.uniform(-0.6, 0.6);
                Some(idx)
            }
            None => None,
        };

        // A chain's later steps: their objects on the table as well (pushes with a free lane).
        for later in also {
            if suite.object_type(later).is_none() {
                continue;
            }
            let Some(idx) = objects.iter().position(|o| o.type_name == later.object) else {
                return Err(place_err("object of a later step"));
            };
            if objects[idx].on_table {
                continue;
            }
            pick_instance(&mut rng, &mut objects[idx], draw.instances);
            let r = objects[idx].footprint();
            let c =
                place(&mut rng, &mut discs, r, push_lane(later)).ok_or_else(|| place_err("object of a later step"))?;
            let o = &mut objects[idx];
            o.on_table = true;
            o.pos = [c[0], c[1], o.half_height()];
            o.yaw = rng.uniform(-0.6, 0.6);
        }

        let spill = if task.family == Family::Wipe || also.iter().any(|t| t.family == Family::Wipe) {
            Some(place(&mut rng, &mut discs, 0.085, None).ok_or_else(|| place_err("spill"))?)
        } else {
            None
        };
        let mat = place(&mut rng, &mut discs, MAT_HALF * 1.2, None).ok_or_else(|| place_err("mat"))?;
        let n_distractors =
            dist.distractors.low + rng.index((dist.distractors.high - dist.distractors.low + 1) as usize) as u32;
        for _ in 0..n_distractors {
            let candidates: Vec<usize> = objects
                .iter()
                .enumerate()
                .filter(|(i, o)| Some(*i) != target && !o.on_table && allowed.contains(&o.type_name.as_str()))
                .map(|(i, _)| i)
                .collect();
            if candidates.is_empty() {
                break;
            }
            let idx = candidates[rng.index(candidates.len())];
            let r = objects[idx].footprint();
            // A crowded scene simply gets fewer distractors.
            if let Some(c) = place(&mut rng, &mut discs, r, None) {
                let o = &mut objects[idx];
                o.on_table = true;
                o.pos = [c[0], c[1], o.half_height()];
                o.yaw = rng.uniform(-1.5, 1.5);
            }
        }

        let points = task.path_points.unwrap_or(TRACE_POINTS);
        let path = if task.family == Family::Trace && task.on_table {
            touch_points(&mut rng, &fixtures, &discs, points).ok_or_else(|| place_err("touch point"))?
        } else if task.family == Family::Trace {
            trace_path(&mut rng, task.path_height, points)
        } else {
            Vec::new()
        };

        let object_phrase = match target {
            Some(i) => format!("{} {}", objects[i].color, objects[i].type_name),
            None => task.object.clone(),
        };
        let light = rng.uniform(dist.light.low, dist.light.high);
        let light_pos = [rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.1), rng.uniform(1.4, 1.9)];
        let a = dist.table_colors[rng.index(dist.table_colors.len())];
        let table_rgb = if dist.table_checker {
            let b = dist.table_colors[rng.index(dist.table_colors.len())];
            [a, [0.5 * (a[0] + b[0]) * 0.8, 0.5 * (a[1] + b[1]) * 0.8, 0.5 * (a[2] + b[2]) * 0.8]]
        } else {
            [a, a]
        };

        Ok(SceneSpec {
            suite: suite.name.clone(),
            suite_version: suite.version,
            task: task.name.clone(),
            instruction: task.instruction.replace("{object}", &object_phrase),
            family: task.family,
            split,
            seed,
            objects,
            target,
            mat,
            spill,
            fixtures,
            light,
            light_pos,
            table_rgb,
            timestep: suite.physics_timestep,
            path,
            state: None,
        })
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

    /// The scene as MJCF text.
    pub fn to_mjcf(&self) -> String {
        let mut x = String::with_capacity(24 * 1024);
        let t = self.table_rgb;
        let l = self.light;
        let _ = write!(
            x,
            r#"<mujoco model="gen2act_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <global offwidth="224" offheight="224" fovy="{fovy}"/>
    <quality shadowsize="2048" offsamples="0"/>
    <map znear="0.01" zfar="20"/>
    <headlight ambient="0.32 0.32 0.32" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="table_tex" type="2d" builtin="checker" width="64" height="64" rgb1="{t00} {t01} {t02}" rgb2="{t10} {t11} {t12}"/>
    <material name="table_mat" texture="table_tex" texrepeat="6 4" specular="0.1" shininess="0.2"/>
    <!-- Objects are speckled, as real ones are textured: point trackers need texture. -->
    <texture name="obj_tex" type="cube" builtin="checker" width="8" height="8" rgb1="1 1 1" rgb2="0.7 0.7 0.7" mark="random" random="0.25" markrgb="0.25 0.25 0.25"/>
{obj_assets}  </asset>
  <default>
    <geom friction="1.0 0.01 0.001" solref="0.01 1"/>
    <default class="arm">
      <geom contype="2" conaffinity="1" rgba="0.78 0.79 0.81 1" condim="3"/>
      <joint damping="4" armature="0.05"/>
    </default>
    <default class="finger">
      <geom contype="2" conaffinity="1" rgba="0.2 0.2 0.22 1" condim="4" friction="1.6 0.02 0.002"/>
    </default>
    <default class="obj">
      <!-- Low friction with the table (MuJoCo takes the larger of two geoms' values), so a
           pushed can slides rather than tips; the fingers' high friction still holds a grasp. -->
      <geom contype="1" conaffinity="1" condim="4" friction="0.5 0.01 0.001"/>
    </default>
    <default class="fixture">
      <geom contype="1" conaffinity="1" rgba="0.85 0.84 0.80 1"/>
    </default>
    <default class="decor">
      <geom contype="0" conaffinity="0"/>
    </default>
  </default>
  <worldbody>
    <light name="key" pos="{lx} {ly} {lz}" dir="{ldx} {ldy} {ldz}" diffuse="{l} {l} {l}" specular="0.1 0.1 0.1" castshadow="true"/>
    <camera name="front" pos="{cx} {cy} {cz}" xyaxes="1 0 0 0 0.7614 0.6483" fovy="{fovy}"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 {floor}" rgba="0.35 0.36 0.38 1"/>
    <geom name="wall" class="decor" type="box" size="2 0.02 1.2" pos="0 0.9 0.2" rgba="0.70 0.72 0.75 1"/>
    <geom name="table" type="box" size="0.45 0.3 0.02" pos="0 0 -0.02" material="table_mat" friction="0.5 0.005 0.0001"/>
    <geom name="table_leg" class="decor" type="box" size="0.4 0.25 0.36" pos="0 0 -0.39" rgba="0.3 0.25 0.2 1"/>
    <geom name="mat" class="decor" type="box" size="{mh} {mh} 0.0015" pos="{mx} {my} 0.0015" rgba="0.20 0.62 0.28 1"/>
"#,
            dt = self.timestep,
            obj_assets = self.objects.iter().fold(String::new(), |mut a, o| {
                let _ = writeln!(
                    a,
                    r#"    <material name="mat_{}" texture="obj_tex" rgba="{} {} {} 1" specular="0.2"/>"#,
                    shape_key(o.shape),
                    f3(o.rgb[0]),
                    f3(o.rgb[1]),
                    f3(o.rgb[2])
                );
                a
            }),
            fovy = CAMERA_FOVY_DEG,
            t00 = f3(t[0][0]),
            t01 = f3(t[0][1]),
            t02 = f3(t[0][2]),
            t10 = f3(t[1][0]),
            t11 = f3(t[1][1]),
            t12 = f3(t[1][2]),
            lx = f5(self.light_pos[0]),
            ly = f5(self.light_pos[1]),
            lz = f5(self.light_pos[2]),
            ldx = f5(-self.light_pos[0]),
            ldy = f5(-self.light_pos[1]),
            ldz = f5(-self.light_pos[2]),
            l = f3(l),
            cx = CAMERA_POS[0],
            cy = CAMERA_POS[1],
            cz = CAMERA_POS[2],
            floor = FLOOR_Z,
            mh = MAT_HALF,
            mx = f5(self.mat[0]),
            my = f5(self.mat[1]),
        );
        self.write_robot(&mut x);
        self.write_fixtures(&mut x);
        for o in &self.objects {
            write_object(&mut x, o);
        }
        self.write_spill(&mut x);
        write_human(&mut x);
        x.push_str("  </worldbody>\n");
        write_actuators(&mut x);
        x.push_str("</mujoco>\n");
        x
    }

    fn write_robot(&self, x: &mut String) {
        let [bx, by, bz] = ROBOT_BASE;
        let _ = write!(
            x,
            r#"    <body name="robot" pos="{bx} {by} {bz}">
      <geom name="pedestal" class="decor" type="cylinder" size="0.07 0.485" pos="0 0 -0.265" rgba="0.25 0.26 0.28 1"/>
      <body name="link1" pos="0 0 0.22" childclass="arm" gravcomp="1">
        <joint name="j1" axis="0 0 1" range="-3.4 3.4"/>
        <geom type="cylinder" size="0.06 0.03"/>
        <body name="link2" pos="0 0 0.04" gravcomp="1">
          <joint name="j2" axis="-1 0 0" range="-2.0 2.0"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.5" size="0.035"/>
          <body name="link3" pos="0 0 0.5" gravcomp="1">
            <joint name="j3" axis="-1 0 0" range="-2.8 2.8"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.45" size="0.03"/>
            <body name="link4" pos="0 0 0.45" gravcomp="1">
              <joint name="j4" axis="-1 0 0" range="-2.6 2.6"/>
              <geom type="capsule" fromto="0 0 0 0 0 0.05" size="0.026"/>
              <body name="hand" pos="0 0 0.065" gravcomp="1">
                <joint name="j5" axis="0 0 1" range="-3.6 3.6"/>
                <geom name="palm" type="box" size="0.055 0.022 0.014" pos="0 0 0.016" rgba="0.3 0.3 0.33 1"/>
                <site name="ee" pos="0 0 0.085" size="0.004" group="5"/>
                <body name="finger_l" pos="0 0 0.07" gravcomp="1">
                  <joint name="finger_l" type="slide" axis="-1 0 0" range="0 {fo}" damping="1" armature="0.01"/>
                  <geom name="finger_l" class="finger" type="box" size="0.006 0.012 0.04" pos="-0.006 0 0"/>
                </body>
                <body name="finger_r" pos="0 0 0.07" gravcomp="1">
                  <joint name="finger_r" type="slide" axis="1 0 0" range="0 {fo}" damping="1" armature="0.01"/>
                  <geom name="finger_r" class="finger" type="box" size="0.006 0.012 0.04" pos="0.006 0 0"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
"#,
            fo = FINGER_OPEN
        );
    }

    fn write_fixtures(&self, x: &mut String) {
        let f = &self.fixtures;
        let d = FIXTURE_DEPTH / 2.0;
        // Drawer unit: a hollow box open at the front, the drawer slides out along -y.
        let [dx, dy] = [f5(f.drawer[0]), f5(f.drawer[1])];
        let _ = write!(
            x,
            r#"    <body name="drawer_unit" pos="{dx} {dy} 0">
      <geom class="fixture" type="box" size="0.11 {d} 0.006" pos="0 0 0.006"/>
      <geom class="fixture" type="box" size="0.11 {d} 0.006" pos="0 0 0.114"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.06" pos="-0.104 0 0.06"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.06" pos="0.104 0 0.06"/>
      <geom class="fixture" type="box" size="0.11 0.006 0.06" pos="0 {back} 0.06"/>
      <body name="drawer" pos="0 0 0">
        <joint name="drawer" type="slide" axis="0 -1 0" range="0 {dt}" damping="6" frictionloss="0.3"/>
        <geom name="drawer_front" class="fixture" type="box" size="0.096 0.006 0.045" pos="0 {front} 0.06" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.094 {inner} 0.004" pos="0 0.002 0.018" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.004 {inner} 0.025" pos="-0.09 0.002 0.045" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.004 {inner} 0.025" pos="0.09 0.002 0.045" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.094 0.004 0.025" pos="0 {dback} 0.045" rgba="0.55 0.38 0.25 1"/>
        <geom name="drawer_handle" class="fixture" type="capsule" fromto="-0.04 {hy} 0.06 0.04 {hy} 0.06" size="0.008" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="-0.04 {sy} 0.06" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="0.04 {sy} 0.06" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
"#,
            back = f5(d - 0.006),
            dt = DRAWER_TRAVEL,
            front = f5(-d + 0.006),
            inner = f5(d - 0.012),
            dback = f5(d - 0.02),
            hy = f5(-d - HANDLE_STANDOFF),
            so = f5(HANDLE_STANDOFF / 2.0),
            sy = f5(-d - HANDLE_STANDOFF / 2.0),
        );
        // Cabinet with a door hinged on its left front edge, swinging towards the camera.
        let [cx, cy] = [f5(f.cabinet[0]), f5(f.cabinet[1])];
        let w = DOOR_WIDTH / 2.0;
        let _ = write!(
            x,
            r#"    <body name="cabinet" pos="{cx} {cy} 0">
      <geom class="fixture" type="box" size="{w} {d} 0.006" pos="0 0 0.006"/>
      <geom class="fixture" type="box" size="{w} {d} 0.006" pos="0 0 0.174"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.09" pos="{lw} 0 0.09"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.09" pos="{rw} 0 0.09"/>
      <geom class="fixture" type="box" size="{w} 0.006 0.09" pos="0 {back} 0.09"/>
      <body name="door" pos="{hx} {hy} 0">
        <!-- 2 mm proud of the cabinet: static parents do not filter contacts with their children -->
        <joint name="door" type="hinge" axis="0 0 -1" range="0 {dt}" damping="0.15" frictionloss="0.02"/>
        <geom name="door_panel" class="fixture" type="box" size="{w} 0.006 0.084" pos="{w} -0.006 0.092" rgba="0.35 0.50 0.65 1"/>
        <geom name="door_handle" class="fixture" type="capsule" fromto="{hdx} {hdy} 0.05 {hdx} {hdy} 0.13" size="0.008" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="{hdx} {sy} 0.06" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="{hdx} {sy} 0.12" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
"#,
            lw = f5(-w + 0.006),
            rw = f5(w - 0.006),
            back = f5(d - 0.006),
            hx = f5(-w),
            hy = f5(-d - 0.002),
            dt = DOOR_TRAVEL,
            hdx = f5(DOOR_WIDTH - 0.03),
            hdy = f5(-0.012 - HANDLE_STANDOFF),
            so = f5(HANDLE_STANDOFF / 2.0),
            sy = f5(-0.012 - HANDLE_STANDOFF / 2.0),
        );
        let [px, py] = [f5(f.button[0]), f5(f.button[1])];
        let _ = write!(
            x,
            r#"    <body name="button_base" pos="{px} {py} 0">
      <geom class="fixture" type="box" size="0.035 0.035 0.015" pos="0 0 0.015" rgba="0.25 0.25 0.28 1"/>
      <body name="button" pos="0 0 0.04">
        <joint name="button" type="slide" axis="0 0 1" range="-{bt} 0" stiffness="80" damping="1"/>
        <!-- The cap touches only the gripper (contype 0, conaffinity 2), so it can sink into its base. -->
        <geom name="button_cap" type="cylinder" size="0.02 0.01" contype="0" conaffinity="2" rgba="0.85 0.1 0.1 1"/>
      </body>
    </body>
"#,
            bt = BUTTON_TRAVEL
        );
    }

    fn write_spill(&self, x: &mut String) {
        // Cells are mocap bodies: a wiped cell is moved under the table, which needs no
        // model change, so the renderer's GL resources stay valid.
        let cells = self.spill_cells();
        let (hx, hy) = (SPILL_CELL.0 / 2.0, SPILL_CELL.1 / 2.0);
        let (nx, ny) = SPILL_CELLS;
        for i in 0..nx * ny {
            let (px, py, pz) = match cells.get(i) {
                Some(c) => (c[0], c[1], 0.0009),
                None => (PARK_X, -0.5 - 0.05 * i as f64, FLOOR_Z + 0.01),
            };
            let _ = writeln!(
                x,
                r#"    <body name="spill_{i}" mocap="true" pos="{} {} {pz}"><geom class="decor" type="box" size="{hx} {hy} 0.0009" rgba="0.42 0.26 0.10 1"/></body>"#,
                f5(px),
                f5(py)
            );
        }
    }
}

/// Where the human hand and forearm wait, out of the camera's view, when not in use.
pub const HUMAN_PARK: [f64; 3] = [-1.6, 0.6, -0.5];

/// A human hand and forearm (skin-coloured capsules and boxes), driven kinematically by
/// mocap by the human-video generator: a different embodiment from the robot. The hand's
/// frame origin is its grip point; the fingers and thumb hang below the palm around it.
fn write_human(x: &mut String) {
    let [px, py, pz] = HUMAN_PARK;
    let skin = "0.87 0.67 0.53 1";
    let _ = write!(
        x,
        r#"    <body name="human_hand" mocap="true" pos="{px} {py} {pz}">
      <geom name="human_palm" class="decor" type="box" size="0.042 0.046 0.013" pos="-0.012 0 0.04" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.03 -0.033 0.038 0.046 -0.036 0.0" size="0.0085" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.032 -0.011 0.038 0.05 -0.012 -0.004" size="0.009" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.032 0.011 0.038 0.05 0.012 -0.003" size="0.009" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.03 0.033 0.038 0.044 0.036 0.004" size="0.008" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="-0.03 -0.05 0.034 -0.012 -0.042 -0.002" size="0.0095" rgba="{skin}"/>
    </body>
    <body name="human_forearm" mocap="true" pos="{px} {py} {pz}">
      <geom name="human_forearm" class="decor" type="capsule" fromto="0 0 0 0 0 0.26" size="0.03" rgba="{skin}"/>
      <geom name="human_sleeve" class="decor" type="capsule" fromto="0 0 0.24 0 0 0.5" size="0.038" rgba="0.25 0.35 0.55 1"/>
    </body>
"#
    );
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

fn write_object(x: &mut String, o: &PlacedObject) {
    let s = o.scale;
    // The colour is in the object's material (declared with the assets).
    let material = format!("mat_{}", shape_key(o.shape));
    let (c, sn) = ((o.yaw / 2.0).cos(), (o.yaw / 2.0).sin());
    let _ = writeln!(
        x,
        r#"    <body name="{}" pos="{} {} {}" quat="{} 0 0 {}"><freejoint name="{}"/>"#,
        o.body_name(),
        f5(o.pos[0]),
        f5(o.pos[1]),
        f5(o.pos[2]),
        f6(c),
        f6(sn),
        o.body_name()
    );
    let m = |v: f64| f5(v * s);
    match o.shape {
        Shape::Box => {
            let _ = writeln!(
                x,
                r#"      <geom class="obj" type="box" size="{0} {0} {0}" material="{material}" density="900"/>"#,
                m(0.022)
            );
        }
        Shape::Cylinder => {
            let _ = writeln!(
                x,
                r#"      <geom class="obj" type="cylinder" size="{} {}" material="{material}" density="450"/>"#,
                m(0.029),
                m(0.042)
            );
            let _ = writeln!(
                x,
                r#"      <geom class="decor" type="cylinder" size="{} {}" pos="0 0 {}" rgba="0.85 0.85 0.85 1"/>"#,
                m(0.0292),
                m(0.01),
                m(0.016)
            );
        }
        Shape::Mug => {
            let _ = writeln!(
                x,
                r#"      <geom class="obj" type="cylinder" size="{} {}" material="{material}" density="500"/>"#,
                m(0.03),
                m(0.04)
            );
            let _ = writeln!(
                x,
                r#"      <geom class="obj" type="box" size="{} {} {}" pos="{} 0 0" material="{material}" density="500"/>"#,
                m(0.005),
                m(0.007),
                m(0.026),
                m(0.05)
            );
            for z in [0.022, -0.022] {
                let _ = writeln!(
                    x,
                    r#"      <geom class="obj" type="box" size="{} {} {}" pos="{} 0 {}" material="{material}" density="500"/>"#,
                    m(0.011),
                    m(0.007),
                    m(0.005),
                    m(0.04),
                    m(z)
                );
            }
        }
        Shape::Bowl => {
            let _ = writeln!(
                x,
                r#"      <geom class="obj" type="cylinder" size="{} {}" pos="0 0 {}" material="{material}" density="600"/>"#,
                m(0.042),
                m(0.004),
                m(-0.016)
            );
            for k in 0..10 {
                let a = f64::from(k) * std::f64::consts::TAU / 10.0;
                let (ca, sa) = ((a / 2.0).cos(), (a / 2.0).sin());
                let _ = writeln!(
                    x,
                    r#"      <geom class="obj" type="box" size="{} {} {}" pos="{} {} {}" quat="{} 0 0 {}" material="{material}" density="600"/>"#,
                    m(0.005),
                    m(0.019),
                    m(0.018),
                    m(0.058 * a.cos()),
                    m(0.058 * a.sin()),
                    m(0.0),
                    f6(ca),
                    f6(sa)
                );
            }
        }
        Shape::Sponge => {
            let _ = writeln!(
                x,
                r#"      <geom class="obj" type="box" size="{} {} {}" material="{material}" density="150"/>"#,
                m(0.045),
                m(0.028),
                m(0.016)
            );
        }
    }
    x.push_str("    </body>\n");
}

fn write_actuators(x: &mut String) {
    x.push_str(
        r#"  <actuator>
    <position name="j1" joint="j1" kp="700" dampratio="1" ctrlrange="-3.4 3.4"/>
    <position name="j2" joint="j2" kp="900" dampratio="1" ctrlrange="-2.0 2.0"/>
    <position name="j3" joint="j3" kp="700" dampratio="1" ctrlrange="-2.8 2.8"/>
    <position name="j4" joint="j4" kp="350" dampratio="1" ctrlrange="-2.6 2.6"/>
    <position name="j5" joint="j5" kp="200" dampratio="1" ctrlrange="-3.6 3.6"/>
    <position name="finger_l" joint="finger_l" kp="400" dampratio="1" ctrlrange="0 0.04" forcerange="-15 15"/>
    <position name="finger_r" joint="finger_r" kp="400" dampratio="1" ctrlrange="0 0.04" forcerange="-15 15"/>
  </actuator>
"#,
    );
}

fn f3(v: f64) -> String {
    format!("{v:.3}")
}
fn f5(v: f64) -> String {
    format!("{v:.5}")
}
fn f6(v: f64) -> String {
    format!("{v:.6}")
}
