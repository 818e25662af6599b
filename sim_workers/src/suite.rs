//! The task suite: a TOML file that defines tasks, object instances, scene distributions,
//! the robot-data splits and the four generalization levels.
//!
//! Parsing checks everything a later stage relies on, so a [`Suite`] value is always
//! consistent: every name it mentions exists, and the levels really are what they claim
//! against the training split (OTG uses no object type of the robot data, MTG no motion
//! family, G only novel instances of seen types, MG only seen tasks).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::Path;

use protocol::ActionSpace;
use serde::Deserialize;

use crate::error::SimError;

/// The most points a trace task may ask for.
pub const TRACE_MAX_POINTS: usize = 6;

/// The heights above the table a trace path's points are drawn from, metres.
pub const TRACE_HEIGHTS: (f64, f64) = (0.07, 0.18);

/// The suite that ships with the simulator.
pub const BUILTIN_SUITE: &str = include_str!("../assets/suite.toml");

/// Motion families. Each has its own success check and expert plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// Grasp an object and lift it.
    Pick,
    /// Grasp an object and put it down on the mat.
    PickPlace,
    /// Push an object sideways without lifting it.
    Push,
    /// Pull a drawer open.
    SlideOpen,
    /// Push a drawer closed.
    SlideClose,
    /// Swing a hinged door open by its handle.
    HingeOpen,
    /// Swing a hinged door closed.
    HingeClose,
    /// Press a spring-loaded button.
    Press,
    /// Wipe a spill with a held sponge.
    Wipe,
    /// Move the gripper through a path of points in free space, touching nothing. The
    /// path is drawn with the scene and is not in the instruction: only a video of it
    /// says where to go (play data that teaches following the video's motion).
    Trace,
}

impl Family {
    /// The family's name as written in the suite file.
    pub fn as_str(self) -> &'static str {
        match self {
            Family::Pick => "pick",
            Family::PickPlace => "pick_place",
            Family::Push => "push",
            Family::SlideOpen => "slide_open",
            Family::SlideClose => "slide_close",
            Family::HingeOpen => "hinge_open",
            Family::HingeClose => "hinge_close",
            Family::Press => "press",
            Family::Wipe => "wipe",
            Family::Trace => "trace",
        }
    }

    /// Which kind of thing the family manipulates.
    fn target(self) -> TargetKind {
        match self {
            Family::Pick | Family::PickPlace | Family::Push | Family::Wipe => TargetKind::FreeObject,
            Family::SlideOpen | Family::SlideClose => TargetKind::Fixture(Fixture::Drawer),
            Family::HingeOpen | Family::HingeClose => TargetKind::Fixture(Fixture::Door),
            Family::Press => TargetKind::Fixture(Fixture::Button),
            Family::Trace => TargetKind::Nothing,
        }
    }
}

impl fmt::Display for Family {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

enum TargetKind {
    FreeObject,
    Fixture(Fixture),
    /// The task moves nothing; its `object` is written `none`.
    Nothing,
}

/// Articulated fixtures of the tabletop; present in every scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Fixture {
    /// A drawer that slides towards the camera.
    Drawer,
    /// A cabinet door on a vertical hinge.
    Door,
    /// A spring-loaded push button.
    Button,
}

impl Fixture {
    /// The fixture's name in the suite file.
    pub fn as_str(self) -> &'static str {
        match self {
            Fixture::Drawer => "drawer",
            Fixture::Door => "door",
            Fixture::Button => "button",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [Fixture::Drawer, Fixture::Door, Fixture::Button].into_iter().find(|f| f.as_str() == s)
    }
}

/// Free-object shapes the scene builder knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// A cube.
    Box,
    /// An upright cylinder (a can).
    Cylinder,
    /// A cylinder with a handle.
    Mug,
    /// A shallow open bowl.
    Bowl,
    /// A flat soft block.
    Sponge,
}

impl Shape {
    /// Every shape, in the scene's slot order.
    pub const ALL: [Shape; 5] = [Shape::Box, Shape::Cylinder, Shape::Mug, Shape::Bowl, Shape::Sponge];
}

/// Which instances of an object type a split or level draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InstanceSet {
    /// Colours and sizes that the robot data contains.
    Train,
    /// Colours and sizes that it does not (level G).
    Novel,
}

pub use protocol::stage::Level;

/// Where an episode's scene comes from: a data split or an evaluation level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// The robot demonstrations (scripted expert).
    Train,
    /// The teleoperated co-training demos.
    Teleop,
    /// An evaluation level.
    Eval(Level),
}

impl Split {
    /// The two data splits, then the four levels.
    pub fn every() -> impl Iterator<Item = Split> {
        [Split::Train, Split::Teleop].into_iter().chain(Level::ALL.map(Split::Eval))
    }

    /// Parses `train`, `teleop`, or a level name (`MG`, `G`, `OTG`, `MTG`, any case).
    pub fn parse(s: &str) -> Result<Self, SimError> {
        match s.to_ascii_lowercase().as_str() {
            "train" => Ok(Split::Train),
            "teleop" => Ok(Split::Teleop),
            "mg" => Ok(Split::Eval(Level::MG)),
            "g" => Ok(Split::Eval(Level::G)),
            "otg" => Ok(Split::Eval(Level::OTG)),
            "mtg" => Ok(Split::Eval(Level::MTG)),
            _ => Err(SimError::UnknownLevel(s.to_string())),
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Split::Train => f.write_str("train"),
            Split::Teleop => f.write_str("teleop"),
            Split::Eval(l) => l.fmt(f),
        }
    }
}

/// An inclusive range of floats read as `[low, high]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(try_from = "[f64; 2]")]
pub struct Range {
    /// Lower end.
    pub low: f64,
    /// Upper end (>= low).
    pub high: f64,
}

impl TryFrom<[f64; 2]> for Range {
    type Error = String;
    fn try_from([low, high]: [f64; 2]) -> Result<Self, String> {
        if low.is_finite() && high.is_finite() && low <= high {
            Ok(Range { low, high })
        } else {
            Err(format!("range [{low}, {high}] must be finite with low <= high"))
        }
    }
}

/// An inclusive range of counts read as `[low, high]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(try_from = "[u32; 2]")]
pub struct CountRange {
    /// Fewest.
    pub low: u32,
    /// Most.
    pub high: u32,
}

impl TryFrom<[u32; 2]> for CountRange {
    type Error = String;
    fn try_from([low, high]: [u32; 2]) -> Result<Self, String> {
        if low <= high { Ok(CountRange { low, high }) } else { Err(format!("count range [{low}, {high}] is reversed")) }
    }
}

/// A rectangle of the table top.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Left-right extent, metres.
    pub x: Range,
    /// Near-far extent, metres.
    pub y: Range,
}

/// Colours and sizes of one instance set of an object type.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Instances {
    /// Colour names from the suite's `[colors]` table.
    pub colors: Vec<String>,
    /// Multiplier of the shape's nominal size.
    pub scale: Range,
}

/// An object type: its shape and its train and novel instances.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectType {
    /// The geometry family.
    pub shape: Shape,
    /// Instances in the robot data.
    pub train: Instances,
    /// Instances only level G sees.
    pub novel: Instances,
}

impl ObjectType {
    /// The instance set `set`.
    pub fn instances(&self, set: InstanceSet) -> &Instances {
        match set {
            InstanceSet::Train => &self.train,
            InstanceSet::Novel => &self.novel,
        }
    }
}

/// A distribution over scene configurations.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct SceneDist {
    /// Where free objects and the mat are placed.
    pub object_region: Region,
    /// Main light intensity.
    pub light: Range,
    /// Table colours to choose from.
    pub table_colors: Vec<[f64; 3]>,
    /// Whether the table top gets a checker texture.
    pub table_checker: bool,
    /// Uniform jitter of the fixtures' positions, metres.
    pub fixture_jitter: f64,
    /// How many distractor objects to add.
    pub distractors: CountRange,
}

/// One task of the suite.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    /// Unique name.
    pub name: String,
    /// Language instruction template; `{object}` becomes "<colour> <type>".
    pub instruction: String,
    /// The motion family.
    pub family: Family,
    /// The manipulated object type (a key of `[objects]`) or fixture name.
    pub object: String,
    /// Step limit at the control rate.
    pub max_steps: u32,
    /// A trace task's path at this one height above the table, metres (0.07 to 0.18),
    /// instead of points at heights of their own: where the hand is in the image then says
    /// where the point is, which a single view of a path at several heights cannot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path_height: Option<f64>,
    /// A trace task's number of points (1 to [`TRACE_MAX_POINTS`]) instead of
    /// [`crate::scene::TRACE_POINTS`]: one point is a reach to a place only the video shows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path_points: Option<usize>,
    /// A trace task whose points lie on the table instead of in the air: each is where the
    /// closed fingers touch the free table ([`crate::scene::TOUCH_HEIGHT`]), anywhere
    /// between the fixtures and clear of the objects. A motion that ends on a surface: one
    /// view's ray through the hand then meets the table at the point, so the image says
    /// where it is, height included.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub on_table: bool,
}

/// A split or a level: tasks, instance set and scene distribution.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Draw {
    /// A sentence for tables and reports (levels only).
    #[serde(default)]
    pub description: String,
    /// Task names: what a stage that names no tasks draws.
    pub tasks: Vec<String>,
    /// Tasks that also belong to the split or level but that a stage gets only by naming
    /// them (so that adding one changes no existing pipeline's default draw).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub opt_in: Vec<String>,
    /// Which object instances.
    pub instances: InstanceSet,
    /// A key of `[scenes]`.
    pub scene: String,
}

impl Draw {
    /// Every task of the draw: the default ones, then the opt-in ones.
    pub fn all_tasks(&self) -> impl Iterator<Item = &String> {
        self.tasks.iter().chain(&self.opt_in)
    }
}

/// A long-horizon activity of the built-in planner: a sequence of the suite's tasks done on
/// one table, each step starting where the previous one left things.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Activity {
    /// What is asked, in words (the planner's input).
    pub description: String,
    /// The level whose scenes and instances the activity is drawn from.
    pub level: Level,
    /// Task names, in order.
    pub steps: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SuiteFile {
    name: String,
    version: u32,
    control_hz: f64,
    physics_timestep: f64,
    action: ActionSpace,
    objects: BTreeMap<String, ObjectType>,
    colors: BTreeMap<String, [f64; 3]>,
    scenes: BTreeMap<String, SceneDist>,
    tasks: Vec<Task>,
    splits: BTreeMap<String, Draw>,
    levels: BTreeMap<String, Draw>,
    #[serde(default)]
    activities: BTreeMap<String, Activity>,
}

/// A checked task suite.
#[derive(Debug, Clone, PartialEq)]
pub struct Suite {
    /// Suite name.
    pub name: String,
    /// Suite version; part of every episode's identity.
    pub version: u32,
    /// Policy rate.
    pub control_hz: f64,
    /// Physics step, seconds.
    pub physics_timestep: f64,
    /// Physics sub-steps per control step.
    pub substeps: u32,
    /// The binned end-effector action space.
    pub action: ActionSpace,
    /// Object types by name.
    pub objects: BTreeMap<String, ObjectType>,
    /// Named colours.
    pub colors: BTreeMap<String, [f64; 3]>,
    /// Scene distributions by name.
    pub scenes: BTreeMap<String, SceneDist>,
    /// Tasks in file order.
    pub tasks: Vec<Task>,
    /// The robot-data split.
    pub train: Draw,
    /// The teleop split.
    pub teleop: Draw,
    /// The four levels.
    pub levels: BTreeMap<Level, Draw>,
    /// Long-horizon activities by name (the built-in planner's table).
    pub activities: BTreeMap<String, Activity>,
}

impl Suite {
    /// The suite shipped in `assets/suite.toml`.
    pub fn builtin() -> Result<Self, SimError> {
        Self::parse(BUILTIN_SUITE, "builtin suite.toml")
    }

    /// Reads a suite file.
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::Io {
            what: "reading the task suite".into(),
            path: path.to_path_buf(),
            cause: e,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and checks suite text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, SimError> {
        let file: SuiteFile =
            toml::from_str(text).map_err(|e| SimError::Suite { origin: origin.to_string(), message: e.to_string() })?;
        let bad = |message: String| SimError::Suite { origin: origin.to_string(), message };
        file.action.validate().map_err(|e| bad(e.to_string()))?;
        if !(file.control_hz > 0.0 && file.physics_timestep > 0.0) {
            return Err(bad("control_hz and physics_timestep must be positive".into()));
        }
        let substeps_f = 1.0 / (file.control_hz * file.physics_timestep);
        let substeps = substeps_f.round();
        if !(1.0..=100_000.0).contains(&substeps) || (substeps - substeps_f).abs() > 1e-6 {
            return Err(bad(format!(
                "1 / (control_hz * physics_timestep) = {substeps_f} must be a whole number of physics sub-steps"
            )));
        }
        for (name, obj) in &file.objects {
            for set in [&obj.train, &obj.novel] {
                if set.colors.is_empty() {
                    return Err(bad(format!("object `{name}` has an instance set with no colours")));
                }
                if let Some(c) = set.colors.iter().find(|c| !file.colors.contains_key(*c)) {
                    return Err(bad(format!("object `{name}` uses colour `{c}`, which `[colors]` does not define")));
                }
                if set.scale.low <= 0.3 || set.scale.high > 2.0 {
                    return Err(bad(format!("object `{name}` has scale {:?}; keep it within (0.3, 2.0]", set.scale)));
                }
            }
        }
        let shapes: BTreeSet<Shape> = file.objects.values().map(|o| o.shape).collect();
        if shapes.len() != file.objects.len() {
            return Err(bad("two object types share a shape; the scene has one slot per shape".into()));
        }
        for (name, s) in &file.scenes {
            if s.table_colors.is_empty() {
                return Err(bad(format!("scene `{name}` lists no table_colors")));
            }
            if !(0.0..=0.1).contains(&s.fixture_jitter) {
                return Err(bad(format!("scene `{name}` has fixture_jitter {}; use 0 to 0.1 m", s.fixture_jitter)));
            }
            let r = s.object_region;
            if r.x.low < -0.3 || r.x.high > 0.3 || r.y.low < -0.2 || r.y.high > 0.05 {
                return Err(bad(format!(
                    "scene `{name}` places objects at x {:?}, y {:?}; the arm reaches x in [-0.3, 0.3], y in [-0.2, 0.05]",
                    r.x, r.y
                )));
            }
            if s.distractors.high > 2 {
                return Err(bad(format!(
                    "scene `{name}` asks for up to {} distractors; at most 2 fit",
                    s.distractors.high
                )));
            }
        }
        let mut seen = BTreeSet::new();
        for t in &file.tasks {
            if !seen.insert(t.name.as_str()) {
                return Err(bad(format!("task `{}` is defined twice", t.name)));
            }
            match t.family.target() {
                TargetKind::FreeObject if !file.objects.contains_key(&t.object) => {
                    return Err(bad(format!(
                        "task `{}` manipulates `{}`, which `[objects]` does not define",
                        t.name, t.object
                    )));
                }
                TargetKind::Nothing if t.object != "none" => {
                    return Err(bad(format!(
                        "task `{}` of family {} moves nothing; write `object = \"none\"`, not `{}`",
                        t.name, t.family, t.object
                    )));
                }
                TargetKind::Fixture(f) if Fixture::parse(&t.object) != Some(f) => {
                    return Err(bad(format!(
                        "task `{}` of family {} must name the fixture `{}`, not `{}`",
                        t.name,
                        t.family,
                        f.as_str(),
                        t.object
                    )));
                }
                _ => {}
            }
            if t.max_steps == 0 || t.max_steps > 1000 {
                return Err(bad(format!("task `{}` has max_steps {}; use 1 to 1000", t.name, t.max_steps)));
            }
            // The path's settings belong to a trace task alone.
            for (field, set) in [
                ("a path_height", t.path_height.is_some()),
                ("path_points", t.path_points.is_some()),
                ("on_table", t.on_table),
            ] {
                if set && t.family != Family::Trace {
                    return Err(bad(format!(
                        "task `{}` has {field}, which only a task of family trace has; remove it",
                        t.name
                    )));
                }
            }
            if t.on_table && t.path_height.is_some() {
                return Err(bad(format!(
                    "task `{}` has both on_table and a path_height; its points are either on the table or in the air, so keep one",
                    t.name
                )));
            }
            let (low, high) = TRACE_HEIGHTS;
            if let Some(h) = t.path_height.filter(|h| !(low..=high).contains(h)) {
                return Err(bad(format!("task `{}` has path_height {h}; use {low} to {high} metres", t.name)));
            }
            if let Some(n) = t.path_points.filter(|n| !(1..=TRACE_MAX_POINTS).contains(n)) {
                return Err(bad(format!("task `{}` has path_points {n}; use 1 to {}", t.name, TRACE_MAX_POINTS)));
            }
        }
        let check_draw = |what: &str, d: &Draw| -> Result<(), SimError> {
            if d.tasks.is_empty() {
                return Err(bad(format!("{what} lists no tasks")));
            }
            if let Some(t) = d.all_tasks().find(|t| !seen.contains(t.as_str())) {
                return Err(bad(format!("{what} lists task `{t}`, which `[[tasks]]` does not define")));
            }
            if let Some(t) = d.opt_in.iter().find(|t| d.tasks.contains(t)) {
                return Err(bad(format!("{what} lists task `{t}` both in `tasks` and in `opt_in`; keep one")));
            }
            if !file.scenes.contains_key(&d.scene) {
                return Err(bad(format!("{what} uses scene `{}`, which `[scenes]` does not define", d.scene)));
            }
            Ok(())
        };
        let mut splits = file.splits;
        let train = splits.remove("train").ok_or_else(|| bad("`[splits.train]` (the robot data) is missing".into()))?;
        let teleop = splits.remove("teleop").ok_or_else(|| bad("`[splits.teleop]` is missing".into()))?;
        if let Some(extra) = splits.keys().next() {
            return Err(bad(format!("unknown split `{extra}`; the splits are `train` and `teleop`")));
        }
        check_draw("split `train`", &train)?;
        check_draw("split `teleop`", &teleop)?;
        let mut levels = BTreeMap::new();
        for (name, draw) in file.levels {
            let level = match Split::parse(&name) {
                Ok(Split::Eval(l)) => l,
                _ => return Err(bad(format!("unknown level `{name}`; the levels are MG, G, OTG and MTG"))),
            };
            check_draw(&format!("level `{name}`"), &draw)?;
            levels.insert(level, draw);
        }
        if let Some(missing) = Level::ALL.iter().find(|l| !levels.contains_key(l)) {
            return Err(bad(format!("level `{missing}` is not defined")));
        }
        let suite = Suite {
            name: file.name,
            version: file.version,
            control_hz: file.control_hz,
            physics_timestep: file.physics_timestep,
            substeps: substeps as u32,
            action: file.action,
            objects: file.objects,
            colors: file.colors,
            scenes: file.scenes,
            tasks: file.tasks,
            train,
            teleop,
            levels,
            activities: file.activities,
        };
        suite.check_levels().map_err(bad)?;
        for (name, a) in &suite.activities {
            if a.steps.is_empty() {
                return Err(bad(format!("activity `{name}` has no steps")));
            }
            for step in &a.steps {
                suite
                    .check_membership(step, Split::Eval(a.level))
                    .map_err(|e| bad(format!("activity `{name}`: {e}")))?;
            }
        }
        Ok(suite)
    }

    /// Checks that each level is what its name claims, against the training split.
    fn check_levels(&self) -> Result<(), String> {
        // A split's opt-in tasks count as robot data: a pipeline may collect them.
        let train_tasks: BTreeSet<&str> = self.train.all_tasks().map(String::as_str).collect();
        let train_objects: BTreeSet<&str> =
            self.train.all_tasks().filter_map(|t| self.task(t)).map(|t| t.object.as_str()).collect();
        let train_families: BTreeSet<Family> =
            self.train.all_tasks().filter_map(|t| self.task(t)).map(|t| t.family).collect();
        if self.train.instances != InstanceSet::Train {
            return Err("the train split must use `train` instances".into());
        }
        for (level, draw) in &self.levels {
            for name in draw.all_tasks() {
                let Some(t) = self.task(name) else { continue };
                let ok = match level {
                    Level::MG | Level::G => train_tasks.contains(name.as_str()),
                    Level::OTG => !train_objects.contains(t.object.as_str()) && train_families.contains(&t.family),
                    Level::MTG => !train_families.contains(&t.family),
                };
                if !ok {
                    let why = match level {
                        Level::MG | Level::G => "is not a task of the robot data",
                        Level::OTG => "must use an object type absent from the robot data, in a motion family it has",
                        Level::MTG => "must use a motion family absent from the robot data",
                    };
                    return Err(format!("level {level}: task `{name}` {why}"));
                }
            }
            let wants_novel = *level == Level::G;
            if (draw.instances == InstanceSet::Novel) != wants_novel {
                return Err(format!(
                    "level {level} must use `{}` instances",
                    if wants_novel { "novel" } else { "train" }
                ));
            }
            if *level == Level::MG && draw.scene == self.train.scene {
                return Err("level MG must use a scene distribution other than the train split's".into());
            }
        }
        for name in self.teleop.all_tasks() {
            if let Some(t) = self.task(name)
                && (!train_objects.contains(t.object.as_str()) || !train_families.contains(&t.family))
            {
                return Err(format!(
                    "teleop task `{name}` would leak an unseen object type or motion into co-training"
                ));
            }
        }
        Ok(())
    }

    /// Looks up a task by name.
    pub fn task(&self, name: &str) -> Option<&Task> {
        self.tasks.iter().find(|t| t.name == name)
    }

    /// Looks up a task by name, with an error that lists the names.
    pub fn task_or_err(&self, name: &str) -> Result<&Task, SimError> {
        self.task(name).ok_or_else(|| SimError::UnknownTask {
            name: name.to_string(),
            known: self.tasks.iter().map(|t| t.name.clone()).collect::<Vec<_>>().join(", "),
        })
    }

    /// The draw (tasks, instances, scene) of a split or level.
    pub fn draw(&self, split: Split) -> &Draw {
        match split {
            Split::Train => &self.train,
            Split::Teleop => &self.teleop,
            // Every level exists: `parse` refuses a suite without all four.
            Split::Eval(l) => &self.levels[&l],
        }
    }

    /// Checks that `task` belongs to `split`.
    pub fn check_membership(&self, task: &str, split: Split) -> Result<(), SimError> {
        self.task_or_err(task)?;
        let draw = self.draw(split);
        if draw.all_tasks().any(|t| t == task) {
            Ok(())
        } else {
            Err(SimError::TaskNotInLevel {
                task: task.to_string(),
                split: split.to_string(),
                tasks: draw.all_tasks().map(String::as_str).collect::<Vec<_>>().join(", "),
            })
        }
    }

    /// The splits and levels a task belongs to.
    pub fn memberships(&self, task: &str) -> Vec<Split> {
        Split::every().filter(|s| self.draw(*s).all_tasks().any(|t| t == task)).collect()
    }

    /// Whether some split or level draws `task` when a stage names no tasks (false for a
    /// task that is only ever opt-in).
    pub fn drawn_by_default(&self, task: &str) -> bool {
        Split::every().any(|s| self.draw(s).tasks.iter().any(|t| t == task))
    }

    /// The object type of a free-object task, `None` for fixture tasks.
    pub fn object_type(&self, task: &Task) -> Option<&ObjectType> {
        self.objects.get(&task.object)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_suite_parses_and_has_the_promised_breadth() {
        let s = Suite::builtin().expect("builtin suite");
        assert!(s.tasks.len() >= 12);
        let families: BTreeSet<Family> = s.tasks.iter().map(|t| t.family).collect();
        assert!(families.len() >= 4);
        assert!(s.objects.len() >= 4);
        assert_eq!(s.substeps, 200);
    }

    #[test]
    fn a_leaky_otg_level_is_refused() {
        let text = BUILTIN_SUITE.replace(
            "tasks = [\"pick_mug\", \"mug_on_mat\", \"push_bowl\", \"sponge_on_mat\"]",
            "tasks = [\"pick_mug\", \"pick_block\"]",
        );
        let err = Suite::parse(&text, "test").expect_err("leak");
        assert!(err.to_string().contains("level OTG: task `pick_block`"), "{err}");
    }

    #[test]
    fn an_opt_in_task_belongs_to_its_split_but_is_not_drawn_by_default() {
        let s = Suite::builtin().expect("suite");
        assert!(!s.train.tasks.contains(&"trace_path".to_string()));
        assert_eq!(
            s.memberships("trace_path"),
            vec![Split::Train, Split::Teleop, Split::Eval(Level::MG), Split::Eval(Level::G)]
        );
        assert!(s.check_membership("reach_point", Split::Teleop).is_ok());
        assert!(s.check_membership("trace_path", Split::Train).is_ok());
        assert!(!s.drawn_by_default("trace_path") && s.drawn_by_default("open_door"));
        // Listed twice, or an MTG task of a family the robot data may have through an opt-in
        // task, is refused.
        let err = refused(
            "opt_in = [\"trace_path\", \"trace_flat\", \"reach_point\", \"reach_any_height\", \"touch_table\"]",
            "opt_in = [\"trace_path\", \"trace_flat\", \"reach_point\", \"push_can\"]",
        );
        assert!(err.contains("`push_can` both in `tasks` and in `opt_in`"), "{err}");
        let err = refused(
            "tasks = [\"open_door\", \"close_door\", \"press_button\", \"wipe_spill\"]",
            "tasks = [\"open_door\", \"trace_path\"]",
        );
        assert!(err.contains("level MTG: task `trace_path`"), "{err}");
        let err = refused("family = \"trace\"\nobject = \"none\"", "family = \"trace\"\nobject = \"block\"");
        assert!(err.contains("moves nothing; write `object = \"none\"`"), "{err}");
    }

    /// The error of the built-in suite with the first `from` made `to`.
    fn refused(from: &str, to: &str) -> String {
        assert!(BUILTIN_SUITE.contains(from), "{from}");
        Suite::parse(&BUILTIN_SUITE.replacen(from, to, 1), "t").expect_err(to).to_string()
    }

    #[test]
    fn a_path_height_belongs_to_a_trace_task_and_lies_in_the_trace_heights() {
        let s = Suite::builtin().expect("suite");
        assert_eq!(s.task("trace_flat").and_then(|t| t.path_height), Some(0.13));
        assert_eq!(s.task("trace_path").and_then(|t| t.path_height), None);
        let err = refused("path_height = 0.13", "path_height = 0.5");
        assert!(err.contains("task `trace_flat` has path_height 0.5; use 0.07 to 0.18 metres"), "{err}");
        let err = refused(
            "family = \"press\"\nobject = \"button\"\nmax_steps = 25",
            "family = \"press\"\nobject = \"button\"\nmax_steps = 25\npath_height = 0.1",
        );
        assert!(err.contains("task `press_button` has a path_height, which only a task of family trace has"), "{err}");
    }

    #[test]
    fn on_table_belongs_to_a_trace_task_without_a_path_height() {
        let s = Suite::builtin().expect("suite");
        assert!(s.task("touch_table").is_some_and(|t| t.on_table && t.path_height.is_none()));
        assert!(s.task("reach_point").is_some_and(|t| !t.on_table));
        let err = refused("path_points = 1\non_table = true", "path_points = 1\non_table = true\npath_height = 0.1");
        assert!(err.contains("task `touch_table` has both on_table and a path_height"), "{err}");
        let err = refused(
            "family = \"press\"\nobject = \"button\"\nmax_steps = 25",
            "family = \"press\"\nobject = \"button\"\nmax_steps = 25\non_table = true",
        );
        assert!(err.contains("task `press_button` has on_table, which only a task of family trace has"), "{err}");
        // A task without it serializes as before (no `on_table = false`).
        assert!(!serde_json::to_string(s.task("reach_point").expect("task")).expect("json").contains("on_table"));
    }

    #[test]
    fn path_points_belong_to_a_trace_task_and_are_one_to_the_most() {
        let s = Suite::builtin().expect("suite");
        assert_eq!(s.task("reach_point").and_then(|t| t.path_points), Some(1));
        assert_eq!(s.task("trace_flat").and_then(|t| t.path_points), None);
        let err = refused("path_points = 1", "path_points = 0");
        assert!(err.contains("task `reach_point` has path_points 0; use 1 to 6"), "{err}");
        let err = refused(
            "family = \"press\"\nobject = \"button\"\nmax_steps = 25",
            "family = \"press\"\nobject = \"button\"\nmax_steps = 25\npath_points = 2",
        );
        assert!(err.contains("task `press_button` has path_points, which only a task of family trace has"), "{err}");
    }

    #[test]
    fn unknown_fields_name_line_and_column() {
        let text = BUILTIN_SUITE.replace("max_steps = 30\n", "max_steps = 30\nmax_stepz = 3\n");
        let err = Suite::parse(&text, "suite.toml").expect_err("unknown field").to_string();
        assert!(err.contains("suite.toml") && err.contains("max_stepz") && err.contains("line"), "{err}");
    }

    #[test]
    fn missing_names_are_reported() {
        let text = BUILTIN_SUITE.replace("object = \"can\"\nmax_steps = 45", "object = \"jar\"\nmax_steps = 45");
        let err = Suite::parse(&text, "t").expect_err("jar").to_string();
        assert!(err.contains("`jar`"), "{err}");
        let s = Suite::builtin().expect("suite");
        assert!(matches!(s.task_or_err("fly"), Err(SimError::UnknownTask { .. })));
        assert!(matches!(s.check_membership("open_door", Split::Train), Err(SimError::TaskNotInLevel { .. })));
        assert!(matches!(Split::parse("XG"), Err(SimError::UnknownLevel(_))));
    }
}
