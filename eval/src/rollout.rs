//! The pieces of a closed-loop rollout, shared by the `eval` and `chain` kinds: what
//! chooses the actions (an [`Actor`]: a policy in this process, or on a policy server),
//! [`rollout`] itself, where a stage's policies come from and where they run, where its
//! human videos come from, and the digests its records keep.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use protocol::Action;
use protocol::stage::Video;
use sim_workers::GeneratedVideo;
use sim_workers::human::prompt_for;
use sim_workers::{
    EndReason, Env, GenerationRequest, RecordSettings, SceneSpec, SimHumanConfig, SimHumanGenerator, Suite,
    VideoGenerator,
};
use telemetry::prometheus::Histogram;
use trainer::{Image, Policy};

use datagen::with_renderer;
use trainer::Decode;
use training::resize;
use worker::{Context, ExecError, TaskContext};

pub use protocol::records::{EVAL_FORMAT, EVAL_VERSION, EpisodeRecord, EvalShard, MEAN_SUFFIX, PolicyInfo, TaskTiming};

/// The digest of a video's frames (see [`EpisodeRecord::video_digest`]).
pub fn frames_digest(frames: &[sim_workers::Frame]) -> String {
    let mut h = blake3::Hasher::new();
    for f in frames {
        h.update(&f.width.to_le_bytes());
        h.update(&f.height.to_le_bytes());
        h.update(&f.rgb);
    }
    h.finalize().to_hex().to_string()
}

/// The digest of an action sequence (see [`EpisodeRecord::actions_digest`]).
pub fn actions_digest(actions: &[Action]) -> String {
    protocol::ArtifactId::of(&serde_json::to_vec(actions).unwrap_or_default()).to_string()
}

/// The settings of a checkpoint's configuration that differ from its named configuration's
/// (see [`PolicyInfo::settings`]), in the configuration's field order.
pub fn settings_of(config: &trainer::TrainerConfig) -> Vec<String> {
    let base = config.name.split('+').next().unwrap_or_default();
    if !trainer::config::BUILTIN.contains(&base) {
        return Vec::new();
    }
    let Ok(named) = trainer::TrainerConfig::named_or_file(base) else { return Vec::new() };
    let (Ok(mine), Ok(theirs)) = (serde_json::to_value(config), serde_json::to_value(&named)) else {
        return Vec::new();
    };
    let own_fields = ["train.steps", "train.seed", "train.label_sigma"];
    let mut out = Vec::new();
    for (section, fields) in mine.as_object().into_iter().flatten() {
        let Some(fields) = fields.as_object() else { continue };
        for (field, value) in fields {
            let key = format!("{section}.{field}");
            if !own_fields.contains(&key.as_str()) && theirs.get(section).and_then(|s| s.get(field)) != Some(value) {
                out.push(format!("{key}={value}"));
            }
        }
    }
    out
}

/// The recipe digest of a checkpoint (see [`PolicyInfo::recipe`]).
pub fn recipe_of(meta: &trainer::CheckpointMeta) -> String {
    let mut config = meta.config.clone();
    config.train.seed = 0;
    let what = serde_json::json!({
        "variant": meta.variant,
        "config": config,
        "data": meta.data,
        "mixture": meta.mixture,
        "step": meta.step,
    });
    protocol::ArtifactId::of(what.to_string().as_bytes()).to_string()
}

/// Where a rollout's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RolloutTiming {
    /// Physics and control, unstowing included.
    pub physics_s: f64,
    /// Rendering.
    pub render_s: f64,
    /// Policy inference (conditioning included).
    pub inference_s: f64,
}

/// What chooses a rollout's actions: the policy, conditioned on one episode's generated
/// video (or instruction), wherever it runs.
pub trait Actor {
    /// The action chunk for the last `history` frames (oldest first, at the policy's size).
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, ExecError>;
}

/// A policy in this process, conditioned on one episode.
pub struct LocalActor<'a> {
    policy: &'a Policy,
    cond: trainer::EnvCondition,
    decode: Decode,
}

impl<'a> LocalActor<'a> {
    /// Conditions `policy` on `video` (frames at the policy's size) and `instruction`.
    pub fn new(policy: &'a Policy, video: &[Image], instruction: &str) -> Result<Self, ExecError> {
        let cond = policy.condition(video, instruction).context("conditioning the policy")?;
        Ok(LocalActor { policy, cond, decode: Decode::Mode })
    }

    /// Its actions read as `decode` says.
    pub fn decoding(self, decode: Decode) -> Self {
        LocalActor { decode, ..self }
    }
}

impl Actor for LocalActor<'_> {
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, ExecError> {
        let mut chunks = self.policy.act_decoded(&[(history, &self.cond)], self.decode)?;
        chunks.pop().ok_or_else(|| ExecError::Failed("the policy returned no action chunk".into()))
    }
}

/// An actor whose terminate predictions are dropped: the episode ends only at success or
/// the step limit. A diagnostic (the eval parameter `terminate = "ignore"`, [`Terminate::Ignore`]), not the
/// paper's protocol: it separates "the policy stops too early" from "the policy does the
/// wrong thing".
pub struct IgnoreTerminate<'a>(pub Box<dyn Actor + 'a>);

impl Actor for IgnoreTerminate<'_> {
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, ExecError> {
        let mut chunk = self.0.act(history)?;
        for a in &mut chunk {
            a.terminate = false;
        }
        Ok(chunk)
    }
}

/// How a rollout ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutEnd {
    /// Whether the success check passed.
    pub success: bool,
    /// Control steps taken.
    pub steps: u32,
    /// Why it ended.
    pub reason: EndReason,
    /// The grip centre's closest approach to the task's start point, metres
    /// ([`Env::closest_approach`]).
    pub closest_m: Option<f64>,
    /// Whether the robot got hold of what the task moves ([`Env::grasped`]).
    pub grasped: Option<bool>,
    /// The grip centre when the episode ended, metres ([`Env::ee_pose`]).
    pub end_m: [f64; 3],
}

impl RolloutEnd {
    /// [`RolloutEnd::closest_m`] in centimetres, as the records carry it.
    pub fn closest_cm(&self) -> Option<f64> {
        self.closest_m.map(|m| m * 100.0)
    }

    /// [`RolloutEnd::end_m`] in centimetres, as the records carry it.
    pub fn end_cm(&self) -> [f64; 3] {
        self.end_m.map(|m| m * 100.0)
    }
}

/// Runs `actor` in a fresh environment of `spec` until the episode ends, observing as
/// `view` says and feeding the last frames to the actor at the policy's `(image size, history
/// length)`. Returns how it ended and the environment as it ended (a chain continues from
/// it). `actions`, when given, receives every action taken.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    suite: &Suite,
    spec: &SceneSpec,
    actor: &mut dyn Actor,
    (image, history_len): (usize, usize),
    view: RecordSettings,
    mut frames: Option<&mut Vec<sim_workers::Frame>>,
    mut actions: Option<&mut Vec<Action>>,
    inference: Option<&Histogram>,
    timing: &mut RolloutTiming,
) -> Result<(RolloutEnd, Env), ExecError> {
    let t = Instant::now();
    let mut env = Env::new(suite, spec.clone())?;
    env.unstow()?;
    timing.physics_s += t.elapsed().as_secs_f64();
    let mut history: Vec<Image> = Vec::with_capacity(history_len + 1);
    // The actions of the last chunk not yet taken. Every step is rendered into the history,
    // as training's histories are consecutive steps; the policy is asked again when its
    // chunk is used up.
    let mut pending: VecDeque<Action> = VecDeque::new();
    let end = with_renderer::<_, ExecError>(&mut env, view, |r, env| {
        loop {
            let t = Instant::now();
            let frame = r.render(env.data_mut())?;
            history.push(resize(&frame, image)?);
            timing.render_s += t.elapsed().as_secs_f64();
            if let Some(keep) = frames.as_mut() {
                keep.push(frame);
            }
            if history.len() > history_len {
                history.remove(0);
            }
            if pending.is_empty() {
                let t = Instant::now();
                let chunk = actor.act(&history)?;
                let secs = t.elapsed().as_secs_f64();
                timing.inference_s += secs;
                if let Some(h) = inference {
                    h.observe(secs);
                }
                if chunk.is_empty() {
                    return Err(ExecError::Failed("the policy returned an empty action chunk".into()));
                }
                pending.extend(chunk);
            }
            let action = pending.pop_front().expect("a chunk of at least one action");
            let t = Instant::now();
            let outcome = env.step(&action)?;
            timing.physics_s += t.elapsed().as_secs_f64();
            if let Some(keep) = actions.as_mut() {
                keep.push(action);
            }
            if let Some(reason) = outcome.done {
                let success = outcome.success || reason == EndReason::Success;
                return Ok(RolloutEnd {
                    success,
                    steps: env.steps(),
                    reason,
                    closest_m: env.closest_approach(),
                    grasped: env.grasped(),
                    end_m: env.ee_pose().0,
                });
            }
        }
    })?;
    Ok((end, env))
}

/// The policies of a stage: the first output of every `train` input task, checked against
/// the suite's action space.
pub fn load_policies(ctx: &TaskContext, suite: &Suite) -> Result<Vec<(PolicyInfo, Policy)>, ExecError> {
    let mut policies = Vec::new();
    for g in ctx.lease.input_groups.iter().filter(|g| g.kind == "train") {
        let id = g
            .outputs
            .first()
            .ok_or_else(|| ExecError::BadInput(format!("train task {}/{} produced nothing", g.stage, g.shard)))?;
        let path = ctx.fetch(id)?;
        let p = Policy::load(&path).context(format!("the policy of stage `{}`", g.stage))?;
        let m = p.meta().clone();
        if m.action_space != suite.action {
            return Err(ExecError::BadInput(format!(
                "the policy of stage `{}` predicts another action space than suite `{}`'s; train it on this suite's data",
                g.stage, suite.name
            )));
        }
        policies.push((
            PolicyInfo {
                policy: g.stage.clone(),
                variant: m.variant_name.clone(),
                checkpoint: id.to_string(),
                config: m.config.name.clone(),
                dataset: m.data.clone(),
                mixture: m.mixture.clone(),
                steps: m.step,
                label_sigma: m.config.train.label_sigma,
                seed: Some(m.config.train.seed),
                recipe: recipe_of(&m),
                settings: settings_of(&m.config),
            },
            p,
        ));
    }
    if policies.is_empty() {
        return Err(ExecError::BadInput(format!(
            "stage `{}` has no `train` stage among its inputs",
            ctx.lease.stage.name
        )));
    }
    Ok(policies)
}

/// Where a stage's human videos come from: the built-in generator, or a video model served
/// over Zenoh (`generator = "zenoh:NAME"`).
pub struct Videos {
    sim: SimHumanGenerator,
    model: Option<datagen::generator::ZenohGenerator>,
    /// The last generator's identity and version, for the report.
    pub generator_id: String,
    frames: u32,
    fps: f64,
    view: RecordSettings,
}

impl Videos {
    /// From the stage's `generator`, `generator_timeout_secs`, `implausible`, `frames` and
    /// `fps` parameters, rendered as `view` says (the stage's robot frames are).
    pub fn from_params(ctx: &TaskContext, suite: &Suite, p: &Video, view: RecordSettings) -> Self {
        let (frames, fps, implausible) = (p.frames, p.fps, p.implausible);
        let timeout = Duration::from_secs(p.generator_timeout_secs);
        let model = p
            .generator
            .external()
            .map(|name| datagen::generator::ZenohGenerator::new(ctx.session.clone(), ctx.cluster, name, timeout));
        let sim = SimHumanGenerator::new(
            suite.clone(),
            SimHumanConfig {
                implausible,
                width: view.width,
                height: view.height,
                quality: view.quality,
                ..Default::default()
            },
        );
        Videos { sim, model, generator_id: String::new(), frames, fps, view }
    }

    /// The human video for `spec` (its first frame rendered here, arm stowed), generated
    /// with `seed`.
    pub fn generate(&mut self, suite: &Suite, spec: &SceneSpec, seed: u64) -> Result<GeneratedVideo, ExecError> {
        let request = GenerationRequest {
            first_frame: first_frame(suite, spec, self.view)?,
            prompt: prompt_for(&spec.instruction),
            seed,
            frames: self.frames,
            fps: self.fps,
            scene: Some(spec.clone()),
        };
        let video = match self.model.as_mut() {
            Some(g) => g.generate(&request),
            None => self.sim.generate(&request),
        }
        .context(format!("generating the human video of {} seed {}", spec.task, spec.seed))?;
        self.generator_id = format!("{}@{}", video.generator, video.generator_version);
        Ok(video)
    }
}

/// A video's frames at each image size the policies take.
pub struct Resized(Vec<(usize, Vec<Image>)>);

impl Resized {
    /// Resizes `video` for every policy's input size.
    pub fn new(video: &GeneratedVideo, policies: &[(PolicyInfo, Policy)]) -> Result<Self, ExecError> {
        let mut by_size: Vec<(usize, Vec<Image>)> = Vec::new();
        for (_, p) in policies {
            let s = p.meta().config.model.image;
            if !by_size.iter().any(|(z, _)| *z == s) {
                by_size.push((s, video.frames.iter().map(|f| resize(f, s)).collect::<Result<Vec<_>, _>>()?));
            }
        }
        Ok(Resized(by_size))
    }

    /// The frames for `policy`.
    pub fn for_policy(&self, policy: &Policy) -> Result<&[Image], ExecError> {
        let s = policy.meta().config.model.image;
        let found = self.0.iter().find(|(z, _)| *z == s).map(|(_, v)| v.as_slice());
        found.ok_or_else(|| ExecError::Failed(format!("internal error: the video was not resized to {s}x{s}")))
    }
}

/// A policy's input size and history length.
pub fn inputs_of(policy: &Policy) -> (usize, usize) {
    (policy.meta().config.model.image, policy.meta().config.model.history)
}

/// The first frame of a scene, arm stowed, rendered as `view` says.
pub(crate) fn first_frame(
    suite: &Suite,
    spec: &SceneSpec,
    view: RecordSettings,
) -> Result<sim_workers::Frame, ExecError> {
    let mut env = Env::new(suite, spec.clone())?;
    with_renderer(&mut env, view, |r, env| Ok(r.render(env.data_mut())?))
}
