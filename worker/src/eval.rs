//! The `eval` task kind: closed-loop rollouts of trained policies in the simulator, by
//! generalization level, with matched comparisons.
//!
//! A stage lists `train` stages as inputs (their first output is the policy checkpoint). Its
//! episodes are every (level, task, seed) of its `levels`, `tasks` and seeds
//! `seed_start..seed_start + episodes`, sharded over its tasks (`i mod shards`: disjoint
//! seed sets). For each episode the worker builds the scene from the seed, renders the first
//! frame with the arm stowed, generates the human video once (the built-in generator, or
//! `generator = "zenoh:NAME"`), and runs every policy on that same scene and video (common
//! random numbers: differences between policies are paired) at the control rate until it
//! terminates, succeeds or reaches the step limit. Policies are loaded once per task and the
//! renderer stays warm. Outputs: for the first `previews` episodes (default 1; only those
//! of the levels `preview_levels` names, when it does, and whose outcome `preview_outcome`
//! admits, `"any"` unless set) of each policy, an animated PNG of the generated video beside
//! the rollout; last, `eval.json` (one record per policy and
//! episode, naming its preview by artifact id).

use std::time::{Duration, Instant};

use protocol::Action;
use protocol::stage::{Level, PlacementParams, PreviewOutcome, Stage, Terminate, Video, View};
use sim_workers::GeneratedVideo;
use sim_workers::datagen::jobs_for;
use sim_workers::human::prompt_for;
use sim_workers::{
    EndReason, Env, GenerationRequest, RecordSettings, RenderQuality, SceneSpec, SimHumanConfig, SimHumanGenerator,
    Split, Suite, VideoGenerator,
};
use telemetry::prometheus::{Histogram, HistogramOpts, IntCounterVec, Opts};
use trainer::{Image, Policy};

use crate::sim::RENDERER;
use crate::train::resize;
use crate::{Executor, Output, TaskContext};
use trainer::Decode;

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
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, String>;
}

/// A policy in this process, conditioned on one episode.
pub struct LocalActor<'a> {
    policy: &'a Policy,
    cond: trainer::EnvCondition,
    decode: Decode,
}

impl<'a> LocalActor<'a> {
    /// Conditions `policy` on `video` (frames at the policy's size) and `instruction`.
    pub fn new(policy: &'a Policy, video: &[Image], instruction: &str) -> Result<Self, String> {
        let cond = policy.condition(video, instruction).map_err(|e| e.to_string())?;
        Ok(LocalActor { policy, cond, decode: Decode::Mode })
    }
}

impl Actor for LocalActor<'_> {
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, String> {
        let mut chunks = self.policy.act_decoded(&[(history, &self.cond)], self.decode).map_err(|e| e.to_string())?;
        chunks.pop().ok_or_else(|| "the policy returned no action chunk".to_string())
    }
}

/// An actor whose terminate predictions are dropped: the episode ends only at success or
/// the step limit. A diagnostic (the eval parameter `terminate = "ignore"`, [`Terminate::Ignore`]), not the
/// paper's protocol: it separates "the policy stops too early" from "the policy does the
/// wrong thing".
pub struct IgnoreTerminate<'a>(pub Box<dyn Actor + 'a>);

impl Actor for IgnoreTerminate<'_> {
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, String> {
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
) -> Result<(RolloutEnd, Env), String> {
    let t = Instant::now();
    let mut env = Env::new(suite, spec.clone()).map_err(|e| e.to_string())?;
    env.unstow().map_err(|e| e.to_string())?;
    timing.physics_s += t.elapsed().as_secs_f64();
    let mut history: Vec<Image> = Vec::with_capacity(history_len + 1);
    let end = with_renderer(&mut env, view, |r, env| {
        loop {
            let t = Instant::now();
            let frame = r.render(env.data_mut()).map_err(|e| e.to_string())?;
            history.push(resize(&frame, image)?);
            timing.render_s += t.elapsed().as_secs_f64();
            if let Some(keep) = frames.as_mut() {
                keep.push(frame);
            }
            if history.len() > history_len {
                history.remove(0);
            }
            let t = Instant::now();
            let chunk = actor.act(&history)?;
            let secs = t.elapsed().as_secs_f64();
            timing.inference_s += secs;
            if let Some(h) = inference {
                h.observe(secs);
            }
            if chunk.is_empty() {
                return Err("the policy returned an empty action chunk".into());
            }
            for action in chunk {
                let t = Instant::now();
                let outcome = env.step(&action).map_err(|e| e.to_string())?;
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
                        end_m: env.ee_pose().0,
                    });
                }
            }
        }
    })?;
    Ok((end, env))
}

/// Where a stage's policies run: in the sim worker's process (the default), or on a
/// policy server (`placement = "server:NAME"`, NAME a worker with the `policy` capability).
pub enum Placement {
    /// In this process.
    InProcess,
    /// On a policy server.
    Server(crate::policy_server::PolicyClient),
}

impl Placement {
    /// From the stage's `placement` and `policy_timeout_secs` parameters.
    pub fn from_params(ctx: &TaskContext, p: &PlacementParams) -> Self {
        let protocol::stage::Placement::Server(name) = &p.placement else {
            return Placement::InProcess;
        };
        let timeout = match p.policy_timeout_secs {
            0 => crate::policy_server::DEFAULT_TIMEOUT,
            s => Duration::from_secs(s),
        };
        Placement::Server(crate::policy_server::PolicyClient::new(ctx.session.clone(), ctx.cluster, name, timeout))
    }

    /// An actor for one episode of `policy` (checkpoint `info.checkpoint`) conditioned on
    /// `video` and `instruction`, its actions read as `decode` says (a policy server reads
    /// the most likely bins only); the conditioning counts as inference time.
    pub fn actor<'a>(
        &'a self,
        info: &PolicyInfo,
        policy: &'a Policy,
        (video, instruction): (&[Image], &str),
        decode: Decode,
        timing: &mut RolloutTiming,
    ) -> Result<Box<dyn Actor + 'a>, String> {
        let t = Instant::now();
        let actor: Box<dyn Actor + 'a> = match self {
            Placement::InProcess => Box::new(LocalActor { decode, ..LocalActor::new(policy, video, instruction)? }),
            Placement::Server(_) if decode != Decode::Mode => {
                return Err(format!(
                    "`decode = \"mean\"` runs in process only; {}",
                    protocol::stage::DECODE_ON_A_SERVER
                ));
            }
            Placement::Server(client) => {
                let id = protocol::ArtifactId::try_from(info.checkpoint.clone())?;
                Box::new(client.begin(&id, video, instruction)?)
            }
        };
        timing.inference_s += t.elapsed().as_secs_f64();
        Ok(actor)
    }
}

/// The policies of a stage: the first output of every `train` input task, checked against
/// the suite's action space.
pub fn load_policies(ctx: &TaskContext, suite: &Suite) -> Result<Vec<(PolicyInfo, Policy)>, String> {
    let mut policies = Vec::new();
    for g in ctx.lease.input_groups.iter().filter(|g| g.kind == "train") {
        let id = g.outputs.first().ok_or_else(|| format!("train task {}/{} produced nothing", g.stage, g.shard))?;
        let path = ctx.fetch(id)?;
        let p = Policy::load(&path).map_err(|e| format!("the policy of stage `{}`: {e}", g.stage))?;
        let m = p.meta().clone();
        if m.action_space != suite.action {
            return Err(format!(
                "the policy of stage `{}` predicts another action space than suite `{}`'s; train it on this suite's data",
                g.stage, suite.name
            ));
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
        return Err(format!("stage `{}` has no `train` stage among its inputs", ctx.lease.stage.name));
    }
    Ok(policies)
}

/// Where a stage's human videos come from: the built-in generator, or a video model served
/// over Zenoh (`generator = "zenoh:NAME"`).
pub struct Videos {
    sim: SimHumanGenerator,
    model: Option<crate::generator::ZenohGenerator>,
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
            .map(|name| crate::generator::ZenohGenerator::new(ctx.session.clone(), ctx.cluster, name, timeout));
        let sim = SimHumanGenerator::new(
            suite.clone(),
            SimHumanConfig {
                implausible_rate: implausible,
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
    pub fn generate(&mut self, suite: &Suite, spec: &SceneSpec, seed: u64) -> Result<GeneratedVideo, String> {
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
        .map_err(|e| format!("generating the human video of {} seed {}: {e}", spec.task, spec.seed))?;
        self.generator_id = format!("{}@{}", video.generator, video.generator_version);
        Ok(video)
    }
}

/// A video's frames at each image size the policies take.
pub struct Resized(Vec<(usize, Vec<Image>)>);

impl Resized {
    /// Resizes `video` for every policy's input size.
    pub fn new(video: &GeneratedVideo, policies: &[(PolicyInfo, Policy)]) -> Result<Self, String> {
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
    pub fn for_policy(&self, policy: &Policy) -> Result<&[Image], String> {
        let s = policy.meta().config.model.image;
        self.0.iter().find(|(z, _)| *z == s).map(|(_, v)| v.as_slice()).ok_or_else(|| "no resized video".into())
    }
}

/// A policy's input size and history length.
pub fn inputs_of(policy: &Policy) -> (usize, usize) {
    (policy.meta().config.model.image, policy.meta().config.model.history)
}

/// The first frame of a scene, arm stowed, rendered as `view` says.
fn first_frame(suite: &Suite, spec: &SceneSpec, view: RecordSettings) -> Result<sim_workers::Frame, String> {
    let mut env = Env::new(suite, spec.clone()).map_err(|e| e.to_string())?;
    with_renderer(&mut env, view, |r, env| r.render(env.data_mut()).map_err(|e| e.to_string()))
}

/// Runs `f` with this slot thread's renderer, drawing as `view` says and prepared for `env`'s model.
pub(crate) fn with_renderer<T>(
    env: &mut Env,
    view: RecordSettings,
    f: impl FnOnce(&mut sim_workers::Renderer, &mut Env) -> Result<T, String>,
) -> Result<T, String> {
    RENDERER.with(|cell| {
        let mut slot = cell.borrow_mut();
        let r = sim_workers::Renderer::front_in(&mut slot, env.model(), view.width, view.height, view.quality)
            .map_err(|e| e.to_string())?;
        f(r, env)
    })
}

/// The evaluation's metrics in the worker's registry.
#[derive(Clone)]
pub struct EvalMetrics {
    episodes: IntCounterVec,
    pub(crate) inference_seconds: Histogram,
}

impl EvalMetrics {
    /// Registers them.
    pub fn new(m: &crate::WorkerMetrics) -> Self {
        EvalMetrics {
            episodes: telemetry::register(
                &m.registry,
                IntCounterVec::new(
                    Opts::new("g2a_eval_episodes_total", "Evaluation episodes by policy, variant, level and outcome"),
                    &["policy", "variant", "level", "outcome"],
                ),
            ),
            inference_seconds: telemetry::register(
                &m.registry,
                Histogram::with_opts(
                    HistogramOpts::new("g2a_policy_inference_seconds", "Seconds of one policy call (one action chunk)")
                        .buckets(telemetry::FAST_SECONDS_BUCKETS.to_vec()),
                ),
            ),
        }
    }
}

/// The generated video beside the robot rollout, frame by frame: the video's frames are
/// spread over the rollout's length.
pub fn side_by_side(video: &[sim_workers::Frame], robot: &[sim_workers::Frame]) -> Vec<sim_workers::Frame> {
    if video.is_empty() || robot.is_empty() {
        return Vec::new();
    }
    let n = robot.len().max(video.len());
    (0..n)
        .map(|i| {
            let v = &video[i * video.len() / n];
            let r = &robot[i * robot.len() / n];
            sim_workers::preview::hstack(&[v, r])
        })
        .collect()
}

/// Which of a shard's episodes get a preview, policy by policy: each policy's first
/// `previews` episodes whose outcome the stage's `preview_outcome` admits, counting only
/// episodes of `levels` when it names any (the stage's `preview_levels`). A rollout keeps its
/// frames while its policy [`wants`](Self::wants) one; [`take`](Self::take) says, at its end,
/// whether to write it.
struct PreviewPicker {
    left: Vec<usize>,
    levels: Vec<Level>,
    outcome: PreviewOutcome,
}

impl PreviewPicker {
    fn new(policies: usize, previews: usize, levels: Vec<Level>, outcome: PreviewOutcome) -> Self {
        PreviewPicker { left: vec![previews; policies], levels, outcome }
    }

    /// Whether policy `k`'s rollout of `job` may become a preview (its frames are kept).
    fn wants(&self, k: usize, job: &sim_workers::EpisodeJob) -> bool {
        self.left[k] > 0 && (self.levels.is_empty() || self.levels.iter().any(|l| job.split == Split::Eval(*l)))
    }

    /// At the end of a rollout that [`wants`](Self::wants) said yes to: whether it is one.
    fn take(&mut self, k: usize, success: bool) -> bool {
        let take = self.left[k] > 0 && self.outcome.admits(success);
        self.left[k] -= usize::from(take);
        take
    }
}

/// [`side_by_side`] as an animated PNG.
fn preview(video: &[sim_workers::Frame], robot: &[sim_workers::Frame], path: &std::path::Path) -> Result<(), String> {
    let frames = side_by_side(video, robot);
    if frames.is_empty() {
        return Err("nothing to preview".into());
    }
    sim_workers::preview::write_apng(path, &frames, 4).map_err(|e| e.to_string())
}

/// `eval`: rollouts of the input policies on a shard of episodes.
pub struct Eval {
    suite: Suite,
    metrics: EvalMetrics,
}

impl Eval {
    /// With the task suite.
    pub fn new(suite: Suite, metrics: EvalMetrics) -> Self {
        Eval { suite, metrics }
    }
}

/// A stage's images: `size` pixels a side, with `shadows` or not (the human video and the
/// robot's frames alike).
pub fn view(p: &View) -> RecordSettings {
    RecordSettings { width: p.size, height: p.size, quality: RenderQuality { shadows: p.shadows, multisample: false } }
}

impl Executor for Eval {
    fn kind(&self) -> &str {
        "eval"
    }

    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, String> {
        let Stage::Eval(p) = &ctx.stage else { return Err(ctx.not_mine("eval")) };
        let (tasks, levels, decode) = (&p.tasks, &p.levels, p.decode);
        let view = view(&p.rollouts.view);
        let end = p.seed_start.checked_add(p.episodes).ok_or("`seed_start` + `episodes` overflow")?;
        let mut all = Vec::new();
        for l in levels {
            let split = Split::Eval(*l);
            // Tasks a level does not have are skipped when `tasks` names them for another level.
            let names: Vec<String> = if tasks.is_empty() {
                Vec::new()
            } else {
                tasks.iter().filter(|t| self.suite.check_membership(t, split).is_ok()).cloned().collect()
            };
            if !tasks.is_empty() && names.is_empty() {
                continue;
            }
            all.extend(jobs_for(&self.suite, split, &names, p.seed_start..end).map_err(|e| e.to_string())?);
        }
        if all.is_empty() {
            return Err(format!("no episodes: none of the tasks {tasks:?} belongs to the levels {levels:?}"));
        }
        let (shard, shards) = (ctx.lease.task.shard as usize, ctx.lease.shards.max(1) as usize);
        let mine: Vec<_> = all.into_iter().enumerate().filter(|(i, _)| i % shards == shard).map(|(_, j)| j).collect();

        let started = Instant::now();
        let mut policies = load_policies(ctx, &self.suite)?;
        if decode == Decode::Mean {
            policies.iter_mut().for_each(|(info, _)| info.policy.push_str(MEAN_SUFFIX));
        }
        let mut task_timing = TaskTiming { loading_s: started.elapsed().as_secs_f64(), ..TaskTiming::default() };
        let placement = Placement::from_params(ctx, &p.rollouts.placement);
        let mut videos = Videos::from_params(ctx, &self.suite, &p.rollouts.video, view);
        let mut records = Vec::new();
        let mut outputs = Vec::new();
        let total = mine.len() * policies.len();
        let mut picker =
            PreviewPicker::new(policies.len(), p.previews as usize, p.preview_levels.clone(), p.preview_outcome);
        for (e, job) in mine.iter().enumerate() {
            let t = Instant::now();
            let spec = SceneSpec::sample(&self.suite, &job.task, job.split, job.seed).map_err(|e| e.to_string())?;
            let video = videos.generate(
                &self.suite,
                &spec,
                protocol::rng::fnv1a(format!("gen/{}/{}", spec.task, spec.seed).as_bytes()),
            )?;
            task_timing.generation_s += t.elapsed().as_secs_f64();
            let resized = Resized::new(&video, &policies)?;
            let video_digest = frames_digest(&video.frames);
            for (k, (info, policy)) in policies.iter().enumerate() {
                let t = Instant::now();
                let mut robot_frames = Vec::new();
                let keep = picker.wants(k, job).then_some(&mut robot_frames);
                let mut timing = RolloutTiming::default();
                let mut actor = placement.actor(
                    info,
                    policy,
                    (resized.for_policy(policy)?, &spec.instruction),
                    decode,
                    &mut timing,
                )?;
                if p.terminate == Terminate::Ignore {
                    actor = Box::new(IgnoreTerminate(actor));
                }
                let mut taken = Vec::new();
                let (end, _) = rollout(
                    &self.suite,
                    &spec,
                    actor.as_mut(),
                    inputs_of(policy),
                    view,
                    keep,
                    Some(&mut taken),
                    Some(&self.metrics.inference_seconds),
                    &mut timing,
                )
                .map_err(|err| format!("{} on {} seed {}: {err}", info.policy, job.task, job.seed))?;
                let RolloutEnd { success, steps, reason, .. } = end;
                let wall_s = t.elapsed().as_secs_f64();
                let preview_id = if robot_frames.is_empty() || !picker.take(k, success) {
                    None
                } else {
                    let name = format!("preview-{}-{}-{}-{:06}.png", info.policy, job.split, job.task, job.seed);
                    let path = ctx.workdir.join(&name);
                    preview(&video.frames, &robot_frames, &path)?;
                    let id = crate::transfer::hash_file(&path)?;
                    outputs.push(path.into());
                    Some(id.to_string())
                };
                self.metrics
                    .episodes
                    .with_label_values(&[
                        info.policy.as_str(),
                        info.variant.as_str(),
                        job.split.to_string().as_str(),
                        if success { "success" } else { "failure" },
                    ])
                    .inc();
                records.push(EpisodeRecord {
                    policy: info.policy.clone(),
                    variant: info.variant.clone(),
                    task: job.task.clone(),
                    level: job.split.to_string(),
                    seed: job.seed,
                    success,
                    steps,
                    reason,
                    plausibility: video.plausibility,
                    wall_s,
                    physics_s: timing.physics_s,
                    render_s: timing.render_s,
                    inference_s: timing.inference_s,
                    preview: preview_id,
                    actions_digest: actions_digest(&taken),
                    video_digest: video_digest.clone(),
                    closest_cm: end.closest_cm(),
                    end_cm: Some(end.end_cm()),
                });
                let done = e * policies.len() + k + 1;
                ctx.progress(
                    done as f64 / total as f64,
                    &format!(
                        "{done}/{total}: {} {} {} seed {}: {}",
                        info.policy,
                        job.split,
                        job.task,
                        job.seed,
                        if success { "success" } else { "failure" }
                    ),
                );
            }
        }
        let shard = EvalShard {
            version: EVAL_VERSION,
            format: EVAL_FORMAT.into(),
            generator: videos.generator_id,
            policies: policies.into_iter().map(|(i, _)| i).collect(),
            episodes: records,
            task_timing: TaskTiming { run_s: started.elapsed().as_secs_f64(), ..task_timing },
        };
        let text = serde_json::to_vec_pretty(&shard).map_err(|e| e.to_string())?;
        // The records last: the report and the dashboard find them as the last output.
        outputs.push(ctx.output("eval.json", &text)?);
        Ok(outputs)
    }
}

#[cfg(test)]
mod tests {
    use sim_workers::EpisodeJob;
    use sim_workers::OperatorKind;
    use sim_workers::Split;

    #[test]
    fn the_record_version_is_the_kinds_task_key_version() {
        assert_eq!(protocol::spec::kind_version("eval"), super::EVAL_VERSION);
    }

    #[test]
    fn settings_are_what_differs_from_the_named_configuration() {
        use super::settings_of;
        let tiny = trainer::TrainerConfig::named_or_file("tiny").expect("tiny");
        assert!(settings_of(&tiny).is_empty());
        // A stage's track weight and clipping; steps, seed and action targets have columns of
        // their own; a `set` setting is named in the configuration's name and listed too.
        let mut c = tiny.with_setting("model.patch=8").expect("a setting");
        c.name = "tiny+model.patch=8".into();
        c.train.track_weight = 0.25;
        c.train.clip_norm = 0.0;
        c.train.steps = 12_000;
        c.train.seed = 3;
        c.train.label_sigma = 2.0;
        assert_eq!(settings_of(&c), ["model.patch=8", "train.clip_norm=0.0", "train.track_weight=0.25"]);
        // A configuration from a file has no named one to differ from.
        c.name = "my.toml".into();
        assert!(settings_of(&c).is_empty());
    }

    #[test]
    fn previews_are_the_first_episodes_of_the_chosen_levels_and_outcomes() {
        use super::{Level, PreviewOutcome, PreviewPicker};
        let level = |l: &str| Split::parse(l).expect("level");
        let job =
            |l: &str, seed| EpisodeJob { task: "t".into(), split: level(l), seed, operator: OperatorKind::Expert };
        let jobs = [job("MG", 1), job("MTG", 1), job("G", 1), job("MTG", 2), job("MTG", 3)];
        // Two policies; the first succeeds on seeds 2 and 3 of MTG alone, the second never.
        let success = |k: usize, j: &EpisodeJob| k == 0 && j.split == level("MTG") && j.seed >= 2;
        let picked = |previews, levels: &[Level], outcome| {
            let mut p = PreviewPicker::new(2, previews, levels.to_vec(), outcome);
            let mut out = [Vec::new(), Vec::new()];
            for j in &jobs {
                for (k, shown) in out.iter_mut().enumerate() {
                    shown.push(p.wants(k, j) && p.take(k, success(k, j)));
                }
            }
            out
        };
        let [a, b] = picked(2, &[], PreviewOutcome::Any);
        assert_eq!(a, [true, true, false, false, false], "the shard's first");
        assert_eq!(a, b, "every policy on the same episodes");
        let [a, _] = picked(2, &[Level::MTG], PreviewOutcome::Any);
        assert_eq!(a, [false, true, false, true, false]);
        let [a, b] = picked(1, &[], PreviewOutcome::Success);
        assert_eq!(a, [false, false, false, true, false], "the first success");
        assert_eq!(b, [false; 5], "no success, no preview");
        let [a, b] = picked(2, &[Level::MTG], PreviewOutcome::Failure);
        assert_eq!(a, [false, true, false, false, false], "its one failure at MTG");
        assert_eq!(b, [false, true, false, true, false]);
        let [a, _] = picked(0, &[Level::MTG], PreviewOutcome::Any);
        assert_eq!(a, [false; 5], "previews = 0: none");
    }
}
