//! Generated human videos: the `VideoGenerator` contract, and the built-in generator for
//! simulation.
//!
//! The built-in generator is a **simulator**, not a video model. From the scene behind the
//! first frame it animates a human hand and forearm (skin-coloured capsules and boxes on
//! mocap bodies, a different embodiment from the robot, which stays stowed out of view)
//! doing the task in the same MuJoCo scene, seen from the same camera. It knows every
//! motion family of the suite, including those the robot data never has, the way a
//! web-scale video model does. Objects follow the hand kinematically while it holds or
//! pushes them, and physics takes over when it lets go. A plausibility model makes a chosen
//! share of generations implausible in labelled ways, so that failure analysis has ground
//! truth. A real image-to-video model plugs in behind the same [`VideoGenerator`] trait.

use crate::env::Env;
use crate::error::SimError;
use crate::operator::{Waypoint, plan};
use crate::render::{Frame, RenderQuality, Renderer, ViewTweaks};
use crate::rng::{SimRng, fnv1a};
use crate::scene::{self, DOOR_WIDTH, FIXTURE_DEPTH, SceneSpec};
use crate::suite::{Family, Suite};
use crate::tracks::SimTruth;

mod distortion;
use distortion::Distortion;

/// The prompt the paper uses for a task: "A person {task}, static camera".
pub fn prompt_for(instruction: &str) -> String {
    format!("A person {instruction}, static camera")
}

/// What a generator is asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerationRequest {
    /// The first frame (the scene without the robot).
    pub first_frame: Frame,
    /// The text prompt, see [`prompt_for`].
    pub prompt: String,
    /// Generation seed.
    pub seed: u64,
    /// Number of frames to produce, the first frame included.
    pub frames: u32,
    /// Frame rate of the video.
    pub fps: f64,
    /// The scene behind the first frame. Only a simulator can use it; a video model
    /// ignores it.
    pub scene: Option<SceneSpec>,
}

pub use protocol::records::Plausibility;
pub use protocol::stage::Implausible;

/// A generated video and the record of what was asked.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneratedVideo {
    /// Generator identity.
    pub generator: String,
    /// Generator version (part of the cache key).
    pub generator_version: u32,
    /// The prompt.
    pub prompt: String,
    /// The seed.
    pub seed: u64,
    /// Frame rate.
    pub fps: f64,
    /// The frames, the first one being the request's first frame (up to rendering).
    pub frames: Vec<Frame>,
    /// Plausibility label (always `Plausible` for a generator that cannot know).
    pub plausibility: Plausibility,
}

/// An image+text-to-video generator. It is never trained here.
pub trait VideoGenerator {
    /// A stable identifier (for caches and reports).
    fn id(&self) -> &str;
    /// The version; a new version invalidates cached generations.
    fn version(&self) -> u32;
    /// Generates the video for `request`.
    fn generate(&mut self, request: &GenerationRequest) -> Result<GeneratedVideo, SimError>;
}

/// The cache key of a generation: generator id and version, first-frame hash, prompt, seed.
pub fn cache_key(generator: &str, version: u32, request: &GenerationRequest) -> String {
    let mut bytes = Vec::new();
    for part in [generator.as_bytes(), &version.to_le_bytes(), &request.first_frame.rgb, request.prompt.as_bytes()] {
        bytes.extend_from_slice(&(part.len() as u64).to_le_bytes());
        bytes.extend_from_slice(part);
    }
    bytes.extend_from_slice(&request.seed.to_le_bytes());
    bytes.extend_from_slice(&request.frames.to_le_bytes());
    bytes.extend_from_slice(&request.fps.to_le_bytes());
    let a = fnv1a(&bytes);
    let b = fnv1a(&[bytes.as_slice(), b"#2"].concat());
    format!("{a:016x}{b:016x}")
}

/// Settings of the built-in generator.
#[derive(Debug, Clone, PartialEq)]
pub struct SimHumanConfig {
    /// Share of generations made implausible: one share, or the suite's rate of the scene's
    /// split or level ([`Suite::implausible_rate`]).
    pub implausible: Implausible,
    /// Which implausible kinds may be drawn.
    pub kinds: Vec<Plausibility>,
    /// Image width and height.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Shadows and multisampling: a video compared with a robot's frames is rendered as they are.
    pub quality: RenderQuality,
}

impl Default for SimHumanConfig {
    fn default() -> Self {
        SimHumanConfig {
            implausible: Implausible::Share(0.0),
            kinds: Plausibility::IMPLAUSIBLE.to_vec(),
            width: 128,
            height: 128,
            quality: RenderQuality::default(),
        }
    }
}

/// The built-in human-video generator for simulation (see the module documentation).
pub struct SimHumanGenerator {
    suite: Suite,
    config: SimHumanConfig,
    renderer: Option<Renderer>,
}

impl std::fmt::Debug for SimHumanGenerator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimHumanGenerator").field("config", &self.config).finish_non_exhaustive()
    }
}

/// Where the human's shoulder is: front left, out of view; the forearm points at it.
const SHOULDER: [f64; 3] = [-0.6, -0.85, 0.5];
/// Where the hand starts and ends, out of view.
const HAND_HOME: [f64; 3] = [-0.5, -0.62, 0.32];
const HUMAN_SPEED: f64 = 0.5;

fn quat_z(a: f64) -> [f64; 4] {
    [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()]
}

fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// The quaternion that turns +z into the unit vector `d`.
fn quat_from_z(d: [f64; 3]) -> [f64; 4] {
    let c = d[2].clamp(-1.0, 1.0);
    let axis = [-d[1], d[0], 0.0];
    let n = axis[0].hypot(axis[1]);
    if n < 1e-9 {
        return if c > 0.0 { [1.0, 0.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0, 0.0] };
    }
    let half = c.acos() / 2.0;
    let s = half.sin() / n;
    [half.cos(), axis[0] * s, axis[1] * s, 0.0]
}

fn lerp3(a: [f64; 3], b: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s]
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// How the hand moves what it touches during one stretch of the schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Coupling {
    /// A free object moves rigidly with the hand.
    Hold(usize),
    /// A free object slides with the hand, staying on the table.
    Push(usize),
    /// The drawer follows the hand along its slide.
    Drawer,
    /// The door follows the hand around its hinge.
    Door,
    /// The button follows the hand down.
    Button,
}

/// A timed key pose of the hand.
#[derive(Debug, Clone, Copy)]
struct Key {
    t: f64,
    pos: [f64; 3],
    yaw: f64,
    /// Coupling active while moving towards this key.
    coupling: Option<Coupling>,
}

/// The coupling of each waypoint of a family's plan (by index in the plan).
fn couplings(family: Family, plan: &[Waypoint], target: Option<usize>) -> Vec<Option<Coupling>> {
    let n = plan.len();
    let mut out = vec![None; n];
    let closed_span = |c: Coupling, out: &mut Vec<Option<Coupling>>| {
        let mut on = false;
        for (i, w) in plan.iter().enumerate() {
            // The key where the grip closes is reached before holding starts.
            if on && w.closed {
                out[i] = Some(c);
            }
            if w.closed {
                on = true;
            } else if on {
                break;
            }
        }
    };
    let span = |c: Coupling, from: usize, to: usize, out: &mut Vec<Option<Coupling>>| {
        for slot in out.iter_mut().take(to.min(n)).skip(from) {
            *slot = Some(c);
        }
    };
    match (family, target) {
        (Family::Pick | Family::PickPlace | Family::Wipe, Some(t)) => closed_span(Coupling::Hold(t), &mut out),
        (Family::SlideOpen, _) => closed_span(Coupling::Drawer, &mut out),
        (Family::HingeOpen, _) => closed_span(Coupling::Door, &mut out),
        (Family::Push, Some(t)) => span(Coupling::Push(t), 2, n.saturating_sub(1), &mut out),
        (Family::SlideClose, _) => span(Coupling::Drawer, 2, n.saturating_sub(1), &mut out),
        (Family::HingeClose, _) => span(Coupling::Door, 2, n.saturating_sub(1), &mut out),
        (Family::Press, _) => span(Coupling::Button, 2, 3, &mut out),
        _ => {}
    }
    out
}

/// The state of a coupling when it starts: the hand and the thing it moves.
#[derive(Debug, Clone, Copy)]
struct Grip {
    coupling: Coupling,
    hand: [f64; 3],
    yaw: f64,
    obj_pos: [f64; 3],
    obj_quat: [f64; 4],
    joint: f64,
}

impl SimHumanGenerator {
    /// A generator over `suite` with `config`.
    pub fn new(suite: Suite, config: SimHumanConfig) -> Self {
        SimHumanGenerator { suite, config, renderer: None }
    }

    /// What it was made with.
    pub fn config(&self) -> &SimHumanConfig {
        &self.config
    }

    /// The share of its videos of `split` that are implausible.
    pub fn implausible_rate(&self, split: crate::Split) -> f64 {
        match self.config.implausible {
            Implausible::Share(x) => x,
            Implausible::ByLevel => self.suite.implausible_rate(split),
        }
    }

    /// The scene in which a person does `spec`'s task apart from the robot, as a recorded
    /// video of the task would be filmed: the task drawn again in its split with a seed of
    /// its own (from `spec`'s task, seed and `salt`), so the objects stand elsewhere, the
    /// distractors, light and table differ and the hand starts anew; the manipulated object
    /// is `spec`'s instance (colour and size), so the instruction is `spec`'s.
    pub fn recording_scene(&self, spec: &SceneSpec, salt: u64) -> Result<SceneSpec, SimError> {
        let seed = fnv1a(format!("recorded/{}/{}/{salt}", spec.task, spec.seed).as_bytes());
        let mut scene = SceneSpec::sample(&self.suite, &spec.task, spec.split, seed)?;
        if let (Some(a), Some(b)) = (spec.target, scene.target) {
            let drawn = (scene.objects[b].color.clone(), scene.objects[b].rgb);
            let (from, to) = (&spec.objects[a], &mut scene.objects[b]);
            (to.color, to.rgb, to.scale) = (from.color.clone(), from.rgb, from.scale);
            to.pos[2] = to.half_height();
            // A twin keeps another colour than the target's: it takes the one the target
            // was drawn with, which its own colour was drawn to differ from.
            let (color, shape) = (from.color.clone(), from.shape);
            if let Some(t) =
                scene.objects.iter_mut().find(|o| o.twin && o.on_table && o.shape == shape && o.color == color)
            {
                (t.color, t.rgb) = drawn;
            }
        }
        scene.instruction = spec.instruction.clone();
        Ok(scene)
    }

    /// Renders the first frame of a scene exactly as the generator (and the recorder) do.
    pub fn first_frame(&mut self, scene: &SceneSpec) -> Result<Frame, SimError> {
        let mut env = Env::new(&self.suite, scene.clone())?;
        self.renderer_for(&env)?.render(env.data_mut())
    }

    fn renderer_for(&mut self, env: &Env) -> Result<&mut Renderer, SimError> {
        let c = &self.config;
        Renderer::front_in(&mut self.renderer, env.model(), c.width, c.height, c.quality)
    }

    /// Generates a video and, alongside, the simulator state behind each frame.
    pub fn generate_with_truth(
        &mut self,
        request: &GenerationRequest,
        truth: bool,
    ) -> Result<(GeneratedVideo, Option<SimTruth>), SimError> {
        let Some(spec) = request.scene.clone() else {
            return Err(SimError::Request(
                "the built-in simulator generator needs the scene behind the first frame (GenerationRequest::scene)"
                    .into(),
            ));
        };
        if request.frames < 2 || request.frames > 1000 || !(request.fps > 0.0 && request.fps <= 60.0) {
            return Err(SimError::Request(format!(
                "asked for {} frames at {} fps; use 2 to 1000 frames at up to 60 fps",
                request.frames, request.fps
            )));
        }
        let mut rng = SimRng::new(request.seed, &format!("human/{}/{}", spec.task, request.prompt));
        let plausibility = if rng.chance(self.implausible_rate(spec.split)) && !self.config.kinds.is_empty() {
            self.config.kinds[rng.index(self.config.kinds.len())]
        } else {
            Plausibility::Plausible
        };

        let mut env = Env::new(&self.suite, spec.clone())?;
        // The plan, from what the first frame shows (positions off by the perception error);
        // for a wrong-object generation, the same motion aimed elsewhere.
        // A stream of its own, so the plausibility, timing and look drawn from `rng` stay
        // the seed's whatever the perception error.
        let mut eyes = SimRng::new(request.seed, &format!("perception/{}", spec.task));
        let seen = perceived(&spec, self.suite.generator.perception_cm / 100.0, &mut eyes);
        let (waypoints, family, target) =
            self.plan_for(&Env::new(&self.suite, seen.clone())?, &seen, plausibility, &mut rng)?;
        let keys = schedule(&waypoints, &couplings(family, &waypoints, target), &mut rng);
        let duration = f64::from(request.frames - 1) / request.fps;
        let natural = keys.last().map(|k| k.t).unwrap_or(0.0);
        let stretch = if natural > duration { duration / natural } else { 1.0 };
        let stop_at = (plausibility == Plausibility::StopsHalfway).then(|| natural * stretch * rng.uniform(0.35, 0.6));

        let look = Distortion::draw(&env, &spec, plausibility, &mut rng);

        let dt = env.model().opt().timestep;
        let mut frames = Vec::with_capacity(request.frames as usize);
        let mut tr = truth.then(|| SimTruth::for_env(&env, self.config.width, self.config.height));
        let mut grip: Option<Grip> = None;
        let mut t = 0.0;
        // Readied once a video: the scene's textures do not change while it plays.
        let r = self.renderer_for(&env)?;
        for k in 0..request.frames {
            let frame_t = f64::from(k) / request.fps;
            while t + dt / 2.0 < frame_t {
                t += dt;
                let tau = (t / stretch).min(stop_at.map(|s| s / stretch).unwrap_or(f64::INFINITY));
                let (pos, yaw, coupling) = hand_at(&keys, tau);
                drive(&mut env, pos, yaw, coupling, &mut grip, &spec)?;
                env.physics_step();
                if env.physics_steps() % 4 == 0 {
                    env.track_progress();
                }
            }
            let tweaks = look.at(k, request.frames);
            frames.push(r.render_view(env.data_mut(), &tweaks)?);
            if let Some(tr) = tr.as_mut() {
                let seen = r.render_depth_seg_view(env.data_mut(), &tweaks)?;
                tr.push(&env, seen, tweaks.camera.unwrap_or(look.camera));
            }
        }
        let video = GeneratedVideo {
            generator: self.id().to_string(),
            generator_version: self.version(),
            prompt: request.prompt.clone(),
            seed: request.seed,
            fps: request.fps,
            frames,
            plausibility,
        };
        Ok((video, tr))
    }

    fn plan_for(
        &self,
        env: &Env,
        spec: &SceneSpec,
        plausibility: Plausibility,
        rng: &mut SimRng,
    ) -> Result<(Vec<Waypoint>, Family, Option<usize>), SimError> {
        if plausibility != Plausibility::WrongObject {
            return Ok((plan(env), spec.family, spec.target));
        }
        let others: Vec<usize> = spec
            .objects
            .iter()
            .enumerate()
            .filter(|(i, o)| o.on_table && Some(*i) != spec.target)
            .map(|(i, _)| i)
            .collect();
        if let Some(&other) = others.get(rng.index(others.len().max(1))) {
            // The same kind of motion on another object; fixture tasks pick it up instead.
            let family = match spec.family {
                f @ (Family::Pick | Family::PickPlace | Family::Push) => f,
                _ => Family::Pick,
            };
            let mut wrong = spec.clone();
            wrong.target = Some(other);
            wrong.family = family;
            let wrong_env = Env::new(&self.suite, wrong)?;
            return Ok((plan(&wrong_env), family, Some(other)));
        }
        // Nothing else on the table: the same motion, aimed at an empty spot.
        let off = [rng.uniform(0.12, 0.2) * if rng.chance(0.5) { 1.0 } else { -1.0 }, rng.uniform(-0.12, -0.06)];
        let moved = plan(env)
            .into_iter()
            .map(|mut w| {
                w.pos[0] = (w.pos[0] + off[0]).clamp(-0.35, 0.35);
                w.pos[1] = (w.pos[1] + off[1]).clamp(-0.2, 0.1);
                w
            })
            .collect();
        Ok((moved, spec.family, None))
    }
}

impl VideoGenerator for SimHumanGenerator {
    fn id(&self) -> &str {
        "g2a-sim-human"
    }

    /// 2: the hand is planned from positions off by the suite's perception error, and the
    /// implausible share may be the suite's by level.
    fn version(&self) -> u32 {
        2
    }

    fn generate(&mut self, request: &GenerationRequest) -> Result<GeneratedVideo, SimError> {
        self.generate_with_truth(request, false).map(|(v, _)| v)
    }
}

/// The scene as a video model sees it in the first frame: each horizontal coordinate of
/// every object on the table and of every fixture off by a normal error of `sigma` metres.
fn perceived(spec: &SceneSpec, sigma: f64, rng: &mut SimRng) -> SceneSpec {
    let mut seen = spec.clone();
    if sigma <= 0.0 {
        return seen;
    }
    for o in seen.objects.iter_mut().filter(|o| o.on_table) {
        o.pos[0] += sigma * rng.normal();
        o.pos[1] += sigma * rng.normal();
    }
    let f = &mut seen.fixtures;
    for p in [&mut f.drawer, &mut f.cabinet, &mut f.button] {
        p[0] += sigma * rng.normal();
        p[1] += sigma * rng.normal();
    }
    seen
}

fn rotate_z(m: &[f64; 9], a: f64) -> [f64; 9] {
    let (s, c) = a.sin_cos();
    let mut out = [0.0; 9];
    for j in 0..3 {
        let (x, y, z) = (m[j], m[3 + j], m[6 + j]);
        out[j] = c * x - s * y;
        out[3 + j] = s * x + c * y;
        out[6 + j] = z;
    }
    out
}

/// Times the waypoints with human-like variation: a reaction delay, per-segment speed,
/// pauses where the grip changes, and a retreat out of view at the end when the hand is
/// free.
fn schedule(plan: &[Waypoint], couple: &[Option<Coupling>], rng: &mut SimRng) -> Vec<Key> {
    let mut keys =
        vec![Key { t: 0.0, pos: HAND_HOME, yaw: plan.first().map(|w| w.yaw).unwrap_or(0.0), coupling: None }];
    let mut t = rng.uniform(0.1, 0.35);
    keys.push(Key { t, pos: HAND_HOME, yaw: keys[0].yaw, coupling: None });
    let mut prev = plan.first().map(|w| w.closed).unwrap_or(false);
    for (i, w) in plan.iter().enumerate() {
        let Some(last) = keys.last().copied() else { break };
        let d =
            ((w.pos[0] - last.pos[0]).powi(2) + (w.pos[1] - last.pos[1]).powi(2) + (w.pos[2] - last.pos[2]).powi(2))
                .sqrt();
        let turn = (w.yaw - last.yaw).abs() / 3.0;
        t += ((d + 0.05 * turn) / (HUMAN_SPEED * rng.uniform(0.75, 1.3))).max(0.1);
        let c = couple.get(i).copied().flatten();
        keys.push(Key { t, pos: w.pos, yaw: w.yaw, coupling: c });
        if w.closed != prev || w.hold > 0 {
            t += rng.uniform(0.12, 0.3);
            keys.push(Key { t, pos: w.pos, yaw: w.yaw, coupling: c });
        }
        prev = w.closed;
    }
    // Withdraw out of view, unless the task ends with the object in hand (a pick).
    if let Some(last) = keys.last().copied().filter(|k| k.coupling.is_none()) {
        let up = [last.pos[0], last.pos[1], last.pos[2] + 0.08];
        t += 0.25;
        keys.push(Key { t, pos: up, yaw: last.yaw, coupling: None });
        t += 0.6 * rng.uniform(0.8, 1.2);
        keys.push(Key { t, pos: HAND_HOME, yaw: last.yaw, coupling: None });
    }
    keys
}

/// Hand pose at time `t` of the schedule, and the coupling in force.
fn hand_at(keys: &[Key], t: f64) -> ([f64; 3], f64, Option<Coupling>) {
    let Some(i) = keys.iter().position(|k| k.t >= t) else {
        // Past the schedule the hand rests, and keeps what it holds (a pick ends with the
        // object in hand: letting go would drop it in the video's last frames).
        let k = keys.last().map(|k| (k.pos, k.yaw, k.coupling)).unwrap_or((HAND_HOME, 0.0, None));
        return k;
    };
    if i == 0 {
        return (keys[0].pos, keys[0].yaw, None);
    }
    let (a, b) = (keys[i - 1], keys[i]);
    let s = min_jerk(if b.t > a.t { (t - a.t) / (b.t - a.t) } else { 1.0 });
    (lerp3(a.pos, b.pos, s), a.yaw + (b.yaw - a.yaw) * s, b.coupling)
}

/// Moves the hand and forearm, and whatever the hand holds or pushes.
fn drive(
    env: &mut Env,
    hand: [f64; 3],
    yaw: f64,
    coupling: Option<Coupling>,
    grip: &mut Option<Grip>,
    spec: &SceneSpec,
) -> Result<(), SimError> {
    // The fingers point along the grip axis' normal; the thumb is across from them.
    let hq = quat_z(yaw - std::f64::consts::FRAC_PI_2);
    env.set_mocap("human_hand", hand, hq)?;
    let (s, c) = (yaw - std::f64::consts::FRAC_PI_2).sin_cos();
    let back = [-0.05, 0.0, 0.045];
    let wrist = [hand[0] + c * back[0] - s * back[1], hand[1] + s * back[0] + c * back[1], hand[2] + back[2]];
    let d = [SHOULDER[0] - wrist[0], SHOULDER[1] - wrist[1], SHOULDER[2] - wrist[2]];
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
    env.set_mocap("human_forearm", wrist, quat_from_z([d[0] / n, d[1] / n, d[2] / n]))?;

    if grip.map(|g| Some(g.coupling)) != Some(coupling) {
        *grip = match coupling {
            None => None,
            Some(c) => {
                let (obj_pos, obj_quat) = match c {
                    Coupling::Hold(i) | Coupling::Push(i) => {
                        env.object_pose(i).unwrap_or(([0.0; 3], [1.0, 0.0, 0.0, 0.0]))
                    }
                    _ => ([0.0; 3], [1.0, 0.0, 0.0, 0.0]),
                };
                let (drawer, door, button) = env.fixture_state();
                let joint = match c {
                    Coupling::Drawer => drawer,
                    Coupling::Door => door,
                    Coupling::Button => button,
                    _ => 0.0,
                };
                Some(Grip { coupling: c, hand, yaw, obj_pos, obj_quat, joint })
            }
        };
    }
    let Some(g) = *grip else { return Ok(()) };
    let f = &spec.fixtures;
    match g.coupling {
        Coupling::Hold(i) => {
            let dy = yaw - g.yaw;
            let (s, c) = dy.sin_cos();
            let r = [g.obj_pos[0] - g.hand[0], g.obj_pos[1] - g.hand[1], g.obj_pos[2] - g.hand[2]];
            let pos = [hand[0] + c * r[0] - s * r[1], hand[1] + s * r[0] + c * r[1], hand[2] + r[2]];
            env.set_object_pose(i, pos, quat_mul(quat_z(dy), g.obj_quat));
        }
        Coupling::Push(i) => {
            let pos = [g.obj_pos[0] + hand[0] - g.hand[0], g.obj_pos[1] + hand[1] - g.hand[1], g.obj_pos[2]];
            // The hand only pushes once it has reached the object.
            let dir = scene::push_direction(&spec.instruction);
            if (pos[0] - g.obj_pos[0]) * dir > 0.0 {
                env.set_object_pose(i, pos, g.obj_quat);
            }
        }
        Coupling::Drawer => {
            let q = (g.joint - (hand[1] - g.hand[1])).clamp(0.0, scene::DRAWER_TRAVEL);
            env.set_fixtures(Some(q), None, None);
        }
        Coupling::Door => {
            let hinge = [f.cabinet[0] - DOOR_WIDTH / 2.0, f.cabinet[1] - FIXTURE_DEPTH / 2.0];
            let ang = |p: [f64; 3]| (p[1] - hinge[1]).atan2(p[0] - hinge[0]);
            let mut delta = ang(hand) - ang(g.hand);
            delta = (delta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            env.set_fixtures(None, Some((g.joint - delta).clamp(0.0, scene::DOOR_TRAVEL)), None);
        }
        Coupling::Button => {
            let depth = (g.joint + (g.hand[2] - hand[2]).max(0.0)).clamp(0.0, scene::BUTTON_TRAVEL);
            env.set_fixtures(None, None, Some(depth));
        }
    }
    Ok(())
}
