//! The suite file: its schema, and every check a [`Suite`] must pass before it exists.

use std::collections::{BTreeMap, BTreeSet};

use protocol::ActionSpace;
use serde::Deserialize;

use super::*;
use crate::error::SimError;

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
    #[serde(default)]
    generator: GeneratorModel,
}

impl SuiteFile {
    /// The physics sub-steps of one control step: `1 / (control_hz * physics_timestep)`,
    /// which must be whole.
    fn substeps(&self) -> Result<u32, String> {
        self.action.validate().map_err(|e| e.to_string())?;
        if !(self.control_hz > 0.0 && self.physics_timestep > 0.0) {
            return Err("control_hz and physics_timestep must be positive".into());
        }
        let substeps_f = 1.0 / (self.control_hz * self.physics_timestep);
        let substeps = substeps_f.round();
        if !(1.0..=100_000.0).contains(&substeps) || (substeps - substeps_f).abs() > 1e-6 {
            return Err(format!(
                "1 / (control_hz * physics_timestep) = {substeps_f} must be a whole number of physics sub-steps"
            ));
        }
        Ok(substeps as u32)
    }

    /// Every object type's instance sets use defined colours at sane scales, one type a shape.
    fn check_objects(&self) -> Result<(), String> {
        for (name, obj) in &self.objects {
            for set in [&obj.train, &obj.novel] {
                if set.colors.is_empty() {
                    return Err(format!("object `{name}` has an instance set with no colours"));
                }
                if let Some(c) = set.colors.iter().find(|c| !self.colors.contains_key(*c)) {
                    return Err(format!("object `{name}` uses colour `{c}`, which `[colors]` does not define"));
                }
                if set.scale.low <= 0.3 || set.scale.high > 2.0 {
                    return Err(format!("object `{name}` has scale {:?}; keep it within (0.3, 2.0]", set.scale));
                }
            }
        }
        let shapes: BTreeSet<Shape> = self.objects.values().map(|o| o.shape).collect();
        if shapes.len() != self.objects.len() {
            return Err("two object types share a shape; the scene has one slot per shape".into());
        }
        Ok(())
    }

    /// Every scene distribution is drawable and within the arm's reach.
    fn check_scenes(&self) -> Result<(), String> {
        for (name, s) in &self.scenes {
            if s.table_colors.is_empty() {
                return Err(format!("scene `{name}` lists no table_colors"));
            }
            if !(0.0..=0.1).contains(&s.fixture_jitter) {
                return Err(format!("scene `{name}` has fixture_jitter {}; use 0 to 0.1 m", s.fixture_jitter));
            }
            let r = s.object_region;
            if r.x.low < -0.3 || r.x.high > 0.3 || r.y.low < -0.2 || r.y.high > 0.05 {
                return Err(format!(
                    "scene `{name}` places objects at x {:?}, y {:?}; the arm reaches x in [-0.3, 0.3], y in [-0.2, 0.05]",
                    r.x, r.y
                ));
            }
            if s.distractors.high > 2 {
                return Err(format!("scene `{name}` asks for up to {} distractors; at most 2 fit", s.distractors.high));
            }
            if !(0.0..=1.0).contains(&s.twins) {
                return Err(format!("scene `{name}` has twins {}; it is a share of scenes, 0 to 1", s.twins));
            }
        }
        Ok(())
    }

    /// One task names what its family manipulates, and only a trace task has path settings.
    fn check_task(&self, t: &Task) -> Result<(), String> {
        match t.family.target() {
            TargetKind::FreeObject if !self.objects.contains_key(&t.object) => {
                return Err(format!("task `{}` manipulates `{}`, which `[objects]` does not define", t.name, t.object));
            }
            TargetKind::Nothing if t.object != "none" => {
                return Err(format!(
                    "task `{}` of family {} moves nothing; write `object = \"none\"`, not `{}`",
                    t.name, t.family, t.object
                ));
            }
            TargetKind::Fixture(f) if Fixture::parse(&t.object) != Some(f) => {
                return Err(format!(
                    "task `{}` of family {} must name the fixture `{}`, not `{}`",
                    t.name,
                    t.family,
                    f.as_str(),
                    t.object
                ));
            }
            _ => {}
        }
        if t.max_steps == 0 || t.max_steps > 1000 {
            return Err(format!("task `{}` has max_steps {}; use 1 to 1000", t.name, t.max_steps));
        }
        // The path's settings belong to a trace task alone.
        for (field, set) in [
            ("a path_height", t.path_height.is_some()),
            ("path_points", t.path_points.is_some()),
            ("on_table", t.on_table),
        ] {
            if set && t.family != Family::Trace {
                return Err(format!("task `{}` has {field}, which only a task of family trace has; remove it", t.name));
            }
        }
        if t.on_table && t.path_height.is_some() {
            return Err(format!(
                "task `{}` has both on_table and a path_height; its points are either on the table or in the air, so keep one",
                t.name
            ));
        }
        let (low, high) = TRACE_HEIGHTS;
        if let Some(h) = t.path_height.filter(|h| !(low..=high).contains(h)) {
            return Err(format!("task `{}` has path_height {h}; use {low} to {high} metres", t.name));
        }
        if let Some(n) = t.path_points.filter(|n| !(1..=TRACE_MAX_POINTS).contains(n)) {
            return Err(format!("task `{}` has path_points {n}; use 1 to {}", t.name, TRACE_MAX_POINTS));
        }
        Ok(())
    }
}

impl Suite {
    /// Parses and checks suite text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, SimError> {
        let file: SuiteFile =
            toml::from_str(text).map_err(|e| SimError::Suite { origin: origin.to_string(), message: e.to_string() })?;
        let bad = |message: String| SimError::Suite { origin: origin.to_string(), message };
        let substeps = file.substeps().map_err(bad)?;
        file.check_objects().map_err(bad)?;
        file.check_scenes().map_err(bad)?;
        let mut seen = BTreeSet::new();
        for t in &file.tasks {
            if !seen.insert(t.name.as_str()) {
                return Err(bad(format!("task `{}` is defined twice", t.name)));
            }
            file.check_task(t).map_err(bad)?;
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
            protocol::stage::check_share(&format!("{what}'s implausible"), d.implausible).map_err(bad)?;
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
            substeps,
            action: file.action,
            objects: file.objects,
            colors: file.colors,
            scenes: file.scenes,
            tasks: file.tasks,
            train,
            teleop,
            levels,
            activities: file.activities,
            generator: file.generator,
        };
        if !(0.0..=5.0).contains(&suite.generator.perception_cm) {
            return Err(bad(format!(
                "`[generator]` perception_cm is {}; use 0 to 5 centimetres",
                suite.generator.perception_cm
            )));
        }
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
            if matches!(level, Level::MG | Level::OTG | Level::MTG) && draw.scene == self.train.scene {
                return Err(format!("level {level} must use a scene distribution other than the train split's"));
            }
        }
        // A video model fails more often the newer what it is asked to show.
        let rates: Vec<(Level, f64)> = Level::ALL.iter().map(|l| (*l, self.levels[l].implausible)).collect();
        if let Some(w) = rates.windows(2).find(|w| w[0].1 > w[1].1) {
            return Err(format!(
                "level {} has implausible {} above level {}'s {}; the rates must grow with novelty (MG <= G <= OTG <= MTG)",
                w[0].0, w[0].1, w[1].0, w[1].1
            ));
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
}
