//! The task suite: a TOML file that defines tasks, object instances, scene distributions,
//! the robot-data splits and the four generalization levels.
//!
//! Parsing checks everything a later stage relies on, so a [`Suite`] value is always
//! consistent: every name it mentions exists, and the levels really are what they claim
//! against the training split (OTG uses no object type of the robot data, MTG no motion
//! family, G only novel instances of seen types, MG only seen tasks).

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use protocol::ActionSpace;
use serde::Deserialize;

use crate::error::SimError;

mod parse;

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
    /// The share of scenes with a free target that also hold a second instance of the
    /// target's type in another colour (its twin), so that only the colour in the
    /// instruction, or the video, says which of the two is meant. 0 (the default): never.
    #[serde(default)]
    pub twins: f64,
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
    /// The share of the built-in generator's videos of this split or level that are
    /// implausible when a stage asks for the rates by level (`implausible = "by-level"`): a
    /// video model fails more often the newer the objects and motions (MG <= G <= OTG <= MTG,
    /// which the loader checks).
    #[serde(default)]
    pub implausible: f64,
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
    /// What the built-in human-video generator sees of a scene.
    pub generator: GeneratorModel,
}

/// What the built-in human-video generator sees of the scene it animates: a video model sees
/// only the first frame, so the simulator plans the hand from object positions with a
/// perception error instead of the exact ones.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorModel {
    /// Standard deviation, centimetres, of the error in each horizontal coordinate of every
    /// object and fixture position the hand is planned from (0 to 5), drawn anew for each
    /// video.
    #[serde(default)]
    pub perception_cm: f64,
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

    /// The share of implausible videos the built-in generator makes in `split` when a stage
    /// asks for the rates by level ([`Draw::implausible`]).
    pub fn implausible_rate(&self, split: Split) -> f64 {
        self.draw(split).implausible
    }

    /// The object type of a free-object task, `None` for fixture tasks.
    pub fn object_type(&self, task: &Task) -> Option<&ObjectType> {
        self.objects.get(&task.object)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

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
    fn otg_and_mtg_are_drawn_in_unseen_scenes_and_video_failures_grow_with_novelty() {
        let s = Suite::builtin().expect("suite");
        let rates: Vec<f64> = Level::ALL.iter().map(|l| s.implausible_rate(Split::Eval(*l))).collect();
        assert_eq!(rates, [0.1, 0.15, 0.25, 0.35]);
        assert_eq!(s.implausible_rate(Split::Train), 0.1);
        assert_eq!(s.generator.perception_cm, 1.0);
        let err = refused(
            "instances = \"train\"\nscene = \"novel\"\nimplausible = 0.25",
            "instances = \"train\"\nscene = \"train\"\nimplausible = 0.25",
        );
        assert!(err.contains("level OTG must use a scene distribution other than the train split's"), "{err}");
        let err = refused("implausible = 0.35", "implausible = 0.2");
        assert!(err.contains("level OTG has implausible 0.25 above level MTG's 0.2"), "{err}");
        let err = refused("perception_cm = 1.0", "perception_cm = 9.0");
        assert!(err.contains("perception_cm is 9; use 0 to 5 centimetres"), "{err}");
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
