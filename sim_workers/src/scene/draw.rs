//! One draw of a scene from its seed's stream: the fixtures, the task's objects, the spill,
//! the mat, the distractors, a trace task's path and the lighting, in that order (the order
//! is part of every scene: the same seed draws the same numbers for the same things).

use super::*;
use crate::suite::{Draw, Region, SceneDist};

/// How far a target's twin stands from the target at least, centre to centre, metres.
const TWIN_APART: f64 = 0.12;

/// The table as it fills up: the object region, the fixtures' sweeps, and the discs taken.
struct Table<'a> {
    region: Region,
    fixtures: &'a Fixtures,
    discs: Vec<Disc>,
}

impl Table<'_> {
    /// A free spot of radius `r` in the region, taken; with `lane`, a push's offset, the
    /// push's path is kept free too (it must end inside the region and sweep past nothing).
    fn place(&mut self, rng: &mut SimRng, r: f64, lane: Option<[f64; 2]>) -> Option<[f64; 2]> {
        let (region, fixtures) = (self.region, self.fixtures);
        for _ in 0..400 {
            let c = [rng.uniform(region.x.low, region.x.high), rng.uniform(region.y.low, region.y.high)];
            if !clear(&self.discs, c, r) || !outside_fixture_sweeps(fixtures, c, r) {
                continue;
            }
            if let Some(d) = lane {
                let end = [c[0] + d[0], c[1] + d[1]];
                let inside = (region.x.low - 0.03..=region.x.high + 0.03).contains(&end[0]);
                // From where the gripper comes down behind the object (f < 0) to the end.
                let swept = LANE_STOPS.iter().all(|f| {
                    let p = [c[0] + d[0] * f, c[1] + d[1] * f];
                    clear(&self.discs, p, r) && outside_fixture_sweeps(fixtures, p, r)
                });
                if !(inside && swept) {
                    continue;
                }
                for f in LANE_STOPS {
                    self.discs.push(Disc { c: [c[0] + d[0] * f, c[1] + d[1] * f], r });
                }
            }
            self.discs.push(Disc { c, r });
            return Some(c);
        }
        None
    }
}

/// The fixtures, jittered by up to `j` metres, the drawer or door already open where the
/// task (of `family`) closes it.
fn draw_fixtures(rng: &mut SimRng, j: f64, family: Family) -> Fixtures {
    let jit = |rng: &mut SimRng| rng.uniform(-j, j);
    Fixtures {
        drawer: [0.25 + jit(rng), 0.19 + jit(rng)],
        drawer_open: if family == Family::SlideClose { rng.uniform(0.09, 0.12) } else { 0.0 },
        cabinet: [-0.25 + jit(rng), 0.19 + jit(rng)],
        door_open: if family == Family::HingeClose { rng.uniform(1.05, 1.35) } else { 0.0 },
        button: [0.0 + jit(rng), 0.21 + jit(rng) * 0.5],
    }
}

/// Which object types may appear as distractors: those of the draw's own tasks and of the
/// robot data's, so that the robot data never shows an object type that OTG reserves.
fn distractor_types<'a>(suite: &'a Suite, draw: &Draw) -> Vec<&'a str> {
    let mut allowed: Vec<&str> = draw.tasks.iter().filter_map(|t| suite.task(t)).map(|t| t.object.as_str()).collect();
    allowed.extend(suite.train.tasks.iter().filter_map(|t| suite.task(t)).map(|t| t.object.as_str()));
    allowed.sort_unstable();
    allowed.dedup();
    allowed
}

/// One object of each shape, parked off the table (each in its slot on the floor), and with
/// `twins` a second of each after them, for a target's twin.
fn parked_objects(suite: &Suite, twins: bool) -> Result<Vec<PlacedObject>, SimError> {
    let mut objects = Vec::new();
    let copies: &[bool] = if twins { &[false, true] } else { &[false] };
    for &twin in copies {
        for (i, shape) in Shape::ALL.iter().enumerate() {
            let Some((type_name, _)) = suite.objects.iter().find(|(_, o)| o.shape == *shape) else {
                return Err(SimError::Suite {
                    origin: suite.name.clone(),
                    message: format!("no object type has shape {shape:?}; the scene needs one of each"),
                });
            };
            let slot = i + if twin { Shape::ALL.len() } else { 0 };
            objects.push(PlacedObject {
                type_name: type_name.clone(),
                shape: *shape,
                color: String::new(),
                rgb: [0.5; 3],
                scale: 1.0,
                on_table: false,
                pos: [PARK_X + 0.3 * slot as f64, 0.6, FLOOR_Z + nominal_half_height(*shape)],
                yaw: 0.0,
                twin,
            });
        }
    }
    Ok(objects)
}

/// An instance of `o`'s type from `set`: its colour and scale.
fn pick_instance(suite: &Suite, rng: &mut SimRng, o: &mut PlacedObject, set: InstanceSet) {
    let inst = suite.objects[&o.type_name].instances(set);
    let color = &inst.colors[rng.index(inst.colors.len())];
    o.color = color.clone();
    o.rgb = suite.colors[color];
    o.scale = rng.uniform(inst.scale.low, inst.scale.high);
}

/// `o` standing on the table at `c`, turned by `yaw`.
fn stand(o: &mut PlacedObject, c: [f64; 2], yaw: f64) {
    o.on_table = true;
    o.pos = [c[0], c[1], o.half_height()];
    o.yaw = yaw;
}

/// The light's intensity and position, and the table's two colours (a checker, or one).
fn draw_look(rng: &mut SimRng, dist: &SceneDist) -> (f64, [f64; 3], [[f64; 3]; 2]) {
    let light = rng.uniform(dist.light.low, dist.light.high);
    let light_pos = [rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.1), rng.uniform(1.4, 1.9)];
    let a = dist.table_colors[rng.index(dist.table_colors.len())];
    let table_rgb = if dist.table_checker {
        let b = dist.table_colors[rng.index(dist.table_colors.len())];
        [a, [0.5 * (a[0] + b[0]) * 0.8, 0.5 * (a[1] + b[1]) * 0.8, 0.5 * (a[2] + b[2]) * 0.8]]
    } else {
        [a, a]
    };
    (light, light_pos, table_rgb)
}

/// One draw in progress: the stream, the table, the objects.
struct Filling<'a> {
    suite: &'a Suite,
    rng: SimRng,
    table: Table<'a>,
    objects: Vec<PlacedObject>,
    instances: InstanceSet,
}

impl Filling<'_> {
    /// `task`'s object on the table, an instance of the draw's set, turned by up to 0.6 rad,
    /// with a free lane for a push; its index (`None`: it already stands there). `Err(())`: no
    /// room.
    fn put(&mut self, task: &Task) -> Result<Option<usize>, ()> {
        let Some(idx) = self.objects.iter().position(|o| o.type_name == task.object) else { return Err(()) };
        if self.objects[idx].on_table {
            return Ok(None);
        }
        pick_instance(self.suite, &mut self.rng, &mut self.objects[idx], self.instances);
        let r = self.objects[idx].footprint();
        let c = self.table.place(&mut self.rng, r, push_lane(task)).ok_or(())?;
        stand(&mut self.objects[idx], c, self.rng.uniform(-0.6, 0.6));
        Ok(Some(idx))
    }

    /// Up to `n` distractors of the `allowed` types, none the target; a crowded scene
    /// simply gets fewer.
    fn distractors(&mut self, n: u32, allowed: &[&str], target: Option<usize>) {
        for _ in 0..n {
            let candidates: Vec<usize> = self
                .objects
                .iter()
                .enumerate()
                .filter(|(i, o)| {
                    Some(*i) != target && !o.twin && !o.on_table && allowed.contains(&o.type_name.as_str())
                })
                .map(|(i, _)| i)
                .collect();
            if candidates.is_empty() {
                break;
            }
            let idx = candidates[self.rng.index(candidates.len())];
            let r = self.objects[idx].footprint();
            if let Some(c) = self.table.place(&mut self.rng, r, None) {
                stand(&mut self.objects[idx], c, self.rng.uniform(-1.5, 1.5));
            }
        }
    }

    /// With probability `share`, the target's twin on the table: an instance of the draw's
    /// set in another colour than the target's (none where the set has one colour, or no
    /// room is left). Its numbers come from `rng`, a stream of its own, so that a scene
    /// without a twin is drawn as it was before twins existed.
    fn twin(&mut self, rng: &mut SimRng, share: f64, target: usize) {
        if share <= 0.0 || rng.uniform(0.0, 1.0) >= share {
            return;
        }
        let shape = self.objects[target].shape;
        let Some(idx) = self.objects.iter().position(|o| o.twin && o.shape == shape) else { return };
        let inst = self.suite.objects[&self.objects[idx].type_name].instances(self.instances);
        let others: Vec<&String> = inst.colors.iter().filter(|c| **c != self.objects[target].color).collect();
        if others.is_empty() {
            return;
        }
        let color = others[rng.index(others.len())].clone();
        self.objects[idx].rgb = self.suite.colors[&color];
        self.objects[idx].color = color;
        self.objects[idx].scale = rng.uniform(inst.scale.low, inst.scale.high);
        let r = self.objects[idx].footprint();
        // At least TWIN_APART from the target's centre, so that a video's hand (planned from
        // a perceived frame) or a policy's reach says which of the two it means.
        let at = self.objects[target].pos;
        let keep_out = self.table.discs.len();
        self.table.discs.push(Disc { c: [at[0], at[1]], r: (TWIN_APART - r).max(0.0) });
        let spot = self.table.place(rng, r, None);
        self.table.discs.remove(keep_out);
        if let Some(c) = spot {
            stand(&mut self.objects[idx], c, rng.uniform(-1.5, 1.5));
        }
    }
}

impl SceneSpec {
    /// Attempt `attempt` at the scene of `task_name` (and the chain steps `also`) in `split`
    /// for `seed`.
    pub(super) fn sample_attempt(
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
        let fixtures = draw_fixtures(&mut rng, dist.fixture_jitter, task.family);
        let allowed = distractor_types(suite, draw);
        let mut objects = parked_objects(suite, dist.twins > 0.0)?;
        let mut twin_rng = SimRng::new(seed, &format!("twin/{}/{}{chain}/{}/{attempt}", suite.name, task.name, split));
        // Parked objects still get a (train) colour so the scene text is complete.
        for o in objects.iter_mut() {
            pick_instance(suite, if o.twin { &mut twin_rng } else { &mut rng }, o, InstanceSet::Train);
        }
        let table = Table { region: dist.object_region, fixtures: &fixtures, discs: Vec::new() };
        let mut d = Filling { suite, rng, table, objects, instances: draw.instances };
        let place_err = |what: &str| SimError::NoRoom {
            scene: draw.scene.clone(),
            task: task.name.clone(),
            seed,
            what: what.to_string(),
            attempts: MAX_ATTEMPTS,
        };
        // The target first (a push needs a free lane), then a chain's later steps' objects,
        // then the spill and the mat.
        let target = match suite.object_type(task) {
            Some(_) => Some(d.put(task).ok().flatten().ok_or_else(|| place_err("object"))?),
            None => None,
        };
        for later in also.iter().filter(|t| suite.object_type(t).is_some()) {
            d.put(later).map_err(|()| place_err("object of a later step"))?;
        }
        let wipes = task.family == Family::Wipe || also.iter().any(|t| t.family == Family::Wipe);
        let spill =
            if wipes { Some(d.table.place(&mut d.rng, 0.085, None).ok_or_else(|| place_err("spill"))?) } else { None };
        let mat = d.table.place(&mut d.rng, MAT_HALF * 1.2, None).ok_or_else(|| place_err("mat"))?;
        let n = dist.distractors.low + d.rng.index((dist.distractors.high - dist.distractors.low + 1) as usize) as u32;
        // The twin before the distractors: where the table is crowded, they give way.
        if let Some(t) = target {
            d.twin(&mut twin_rng, dist.twins, t);
        }
        d.distractors(n, &allowed, target);
        let points = task.path_points.unwrap_or(TRACE_POINTS);
        let path = if task.family == Family::Trace && task.on_table {
            touch_points(&mut d.rng, &fixtures, &d.table.discs, points).ok_or_else(|| place_err("touch point"))?
        } else if task.family == Family::Trace {
            trace_path(&mut d.rng, task.path_height, points)
        } else {
            Vec::new()
        };
        let object_phrase = match target {
            Some(i) => format!("{} {}", d.objects[i].color, d.objects[i].type_name),
            None => task.object.clone(),
        };
        let (light, light_pos, table_rgb) = draw_look(&mut d.rng, dist);
        Ok(SceneSpec {
            suite: suite.name.clone(),
            suite_version: suite.version,
            task: task.name.clone(),
            instruction: task.instruction.replace("{object}", &object_phrase),
            family: task.family,
            split,
            seed,
            objects: d.objects,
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
}
