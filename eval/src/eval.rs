//! The `eval` task kind: closed-loop rollouts of trained policies in the simulator, by
//! generalization level, with matched comparisons.
//!
//! A stage lists `train` stages as inputs (their first output is the policy checkpoint). Its
//! episodes are every (level, task, seed) of its `levels`, `tasks` and seeds
//! `seed_start..seed_start + episodes`, sharded over its tasks by index (episode `i` goes to
//! shard `i mod shards`, so one seed's levels and tasks may land in several shards). For each episode the worker builds the scene from the seed, renders the first
//! frame with the arm stowed, generates the human video once (the built-in generator, or
//! `generator = "zenoh:NAME"`), and runs every policy on that same scene and video (common
//! random numbers: differences between policies are paired) at the control rate until it
//! terminates, succeeds or reaches the step limit. Policies are loaded once per task and the
//! renderer stays warm. Outputs: for the first `previews` episodes (default 1; only those
//! of the levels `preview_levels` names, when it does, and whose outcome `preview_outcome`
//! admits, `"any"` unless set) of each policy, an animated PNG of the generated video beside
//! the rollout; last, `eval.json` (one record per policy and
//! episode, naming its preview by artifact id).

use std::time::Instant;

use protocol::stage::{EvalParams, Level, PreviewOutcome, Stage, Terminate};
use sim_workers::datagen::jobs_for;
use sim_workers::{EpisodeJob, GeneratedVideo, RecordSettings, SceneSpec, Split, Suite};
use telemetry::prometheus::{Histogram, HistogramOpts, IntCounterVec, Opts};

use datagen::view;
use worker::{ExecError, Executor, Output, TaskContext};

use crate::chain::write_preview;
use crate::placement::Placement;
use crate::rollout::{
    IgnoreTerminate, Resized, RolloutEnd, RolloutTiming, Videos, actions_digest, frames_digest, inputs_of,
    load_policies, rollout,
};
use trainer::{Decode, Policy};

pub use protocol::records::{EVAL_FORMAT, EVAL_VERSION, EpisodeRecord, EvalShard, MEAN_SUFFIX, PolicyInfo, TaskTiming};

/// The evaluation's metrics in the worker's registry.
#[derive(Clone)]
pub struct EvalMetrics {
    episodes: IntCounterVec,
    pub(crate) inference_seconds: Histogram,
}

impl EvalMetrics {
    /// Registers them.
    pub fn new(m: &worker::WorkerMetrics) -> Self {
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

impl Eval {
    /// The stage's episodes: every (level, task, seed) of its parameters, in order.
    fn episodes(&self, p: &EvalParams) -> Result<Vec<EpisodeJob>, ExecError> {
        let end = p
            .seed_start
            .checked_add(p.episodes)
            .ok_or_else(|| ExecError::BadInput("`seed_start` + `episodes` overflow".into()))?;
        let mut all = Vec::new();
        for l in &p.levels {
            let split = Split::Eval(*l);
            // Tasks a level does not have are skipped when `tasks` names them for another level.
            let names: Vec<String> = if p.tasks.is_empty() {
                Vec::new()
            } else {
                p.tasks.iter().filter(|t| self.suite.check_membership(t, split).is_ok()).cloned().collect()
            };
            if !p.tasks.is_empty() && names.is_empty() {
                continue;
            }
            all.extend(jobs_for(&self.suite, split, &names, p.seed_start..end)?);
        }
        if all.is_empty() {
            return Err(ExecError::BadInput(format!(
                "no episodes: none of the tasks {:?} belongs to the levels {:?}",
                p.tasks, p.levels
            )));
        }
        Ok(all)
    }
}

/// One task's evaluation in progress: what every rollout of it shares.
struct Run<'a> {
    eval: &'a Eval,
    ctx: &'a TaskContext<'a>,
    p: &'a EvalParams,
    view: RecordSettings,
    placement: Placement,
    picker: PreviewPicker,
    /// The words of each policy's training instructions ([`trained_words`]).
    trained_words: Vec<Vec<String>>,
    /// The preview files written so far.
    outputs: Vec<Output>,
}

/// One episode's scene and generated video, which every policy is rolled out on.
struct Episode<'a> {
    job: &'a EpisodeJob,
    spec: SceneSpec,
    video: GeneratedVideo,
    resized: Resized,
    video_digest: String,
}

impl Run<'_> {
    /// Rolls policy `k` out on `ep`; writes its preview when the picker wants one.
    fn roll(
        &mut self,
        ep: &Episode,
        k: usize,
        (info, policy): &(PolicyInfo, Policy),
    ) -> Result<EpisodeRecord, ExecError> {
        let (job, spec) = (ep.job, &ep.spec);
        let t = Instant::now();
        let mut robot_frames = Vec::new();
        let keep = self.picker.wants(k, job).then_some(&mut robot_frames);
        let mut timing = RolloutTiming::default();
        let conditioning = (ep.resized.for_policy(policy)?, spec.instruction.as_str());
        let mut actor = self.placement.actor(info, policy, conditioning, self.p.decode, &mut timing)?;
        if self.p.terminate == Terminate::Ignore {
            actor = Box::new(IgnoreTerminate(actor));
        }
        let mut taken = Vec::new();
        let suite = &self.eval.suite;
        let inference = Some(&self.eval.metrics.inference_seconds);
        let (end, _) = rollout(
            suite,
            spec,
            actor.as_mut(),
            inputs_of(policy),
            self.view,
            keep,
            Some(&mut taken),
            inference,
            &mut timing,
        )
        .map_err(|err| err.context(format!("{} on {} seed {}", info.policy, job.task, job.seed)))?;
        let RolloutEnd { success, steps, reason, .. } = end;
        let wall_s = t.elapsed().as_secs_f64();
        let preview_id = if robot_frames.is_empty() || !self.picker.take(k, success) {
            None
        } else {
            let name = format!("preview-{}-{}-{}-{:06}.png", info.policy, job.split, job.task, job.seed);
            Some(write_preview(self.ctx, &name, &side_by_side(&ep.video.frames, &robot_frames), &mut self.outputs)?)
        };
        let level = job.split.to_string();
        // Both outcomes' series exist once either does: a success rate with no success yet is
        // 0 on a dashboard, not "no data".
        for (outcome, this) in [("success", success), ("failure", !success)] {
            let labels = [info.policy.as_str(), info.variant.as_str(), level.as_str(), outcome];
            self.eval.metrics.episodes.with_label_values(&labels).inc_by(u64::from(this));
        }
        Ok(EpisodeRecord {
            policy: info.policy.clone(),
            variant: info.variant.clone(),
            task: job.task.clone(),
            level,
            seed: job.seed,
            success,
            steps,
            reason,
            plausibility: ep.video.plausibility,
            wall_s,
            physics_s: timing.physics_s,
            render_s: timing.render_s,
            inference_s: timing.inference_s,
            preview: preview_id,
            actions_digest: actions_digest(&taken),
            video_digest: ep.video_digest.clone(),
            closest_cm: end.closest_cm(),
            end_cm: Some(end.end_cm()),
            grasped: end.grasped,
            new_words: new_words(&spec.instruction, &self.trained_words[k]),
            twin: spec.target.map(|_| spec.objects.iter().any(|o| o.twin && o.on_table)),
        })
    }
}

impl Executor for Eval {
    fn kind(&self) -> &str {
        "eval"
    }

    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::Eval(p) = &ctx.stage else { return Err(ctx.not_mine("eval")) };
        let mine = ctx.my_share(&self.episodes(p)?);
        let view = view(&p.rollouts.view);
        let started = Instant::now();
        let mut policies = load_policies(ctx, &self.suite)?;
        if p.decode == Decode::Mean {
            policies.iter_mut().for_each(|(info, _)| info.policy.push_str(MEAN_SUFFIX));
        }
        let mut task_timing = TaskTiming { loading_s: started.elapsed().as_secs_f64(), ..TaskTiming::default() };
        let mut videos = Videos::from_params(ctx, &self.suite, &p.rollouts.video, view);
        let mut run = Run {
            eval: self,
            ctx,
            p,
            view,
            placement: Placement::from_params(ctx, &p.rollouts.placement),
            picker: PreviewPicker::new(
                policies.len(),
                p.previews as usize,
                p.preview_levels.clone(),
                p.preview_outcome,
            ),
            trained_words: policies
                .iter()
                .map(|(info, policy)| trained_words(ctx, info, policy))
                .collect::<Result<_, _>>()?,
            outputs: Vec::new(),
        };
        let mut records = Vec::new();
        let total = mine.len() * policies.len();
        for (e, job) in mine.iter().enumerate() {
            let t = Instant::now();
            let spec = SceneSpec::sample(&self.suite, &job.task, job.split, job.seed)?;
            let seed = protocol::rng::fnv1a(format!("gen/{}/{}", spec.task, spec.seed).as_bytes());
            let video = videos.generate(&self.suite, &spec, seed)?;
            task_timing.generation_s += t.elapsed().as_secs_f64();
            let resized = Resized::new(&video, &policies)?;
            let video_digest = frames_digest(&video.frames);
            let ep = Episode { job, spec, video, resized, video_digest };
            for (k, policy) in policies.iter().enumerate() {
                let record = run.roll(&ep, k, policy)?;
                let done = e * policies.len() + k + 1;
                let outcome = if record.success { "success" } else { "failure" };
                let line = format!(
                    "{done}/{total}: {} {} {} seed {}: {outcome}",
                    record.policy, job.split, job.task, job.seed
                );
                ctx.progress(done as f64 / total as f64, &line);
                records.push(record);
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
        let mut outputs = run.outputs;
        // The records last: the report and the dashboard find them as the last output.
        outputs.push(ctx.output_json("eval.json", &shard)?);
        Ok(outputs)
    }
}

/// The words of the instructions `info`'s policy was trained on: its dataset manifest's demos
/// of the sources its mixture draws (every demo where it names none; a train stage's `splits`
/// are not recorded, so all of the sources' splits count). A policy trained from a local
/// folder (`g2a train`), whose data is no artifact, falls back to its language encoder's
/// vocabulary, which has every word of the suite.
fn trained_words(ctx: &TaskContext, info: &PolicyInfo, policy: &Policy) -> Result<Vec<String>, ExecError> {
    let Ok(id) = protocol::ArtifactId::try_from(info.dataset.clone()) else {
        return Ok(policy.meta().vocabulary.clone());
    };
    let path = ctx.fetch(&id)?;
    let bytes = std::fs::read(&path).map_err(|e| ExecError::storage("reading", &path, e))?;
    let manifest: sim_workers::datagen::Manifest = serde_json::from_slice(&bytes).map_err(|e| {
        ExecError::BadInput(format!("the dataset {id} of policy `{}` is not a dataset manifest: {e}", info.policy))
    })?;
    let drawn = |op: &str| info.mixture.is_empty() || info.mixture.iter().any(|c| c.source == op && c.weight > 0.0);
    let instructions = manifest.pairs.iter().filter(|r| drawn(&r.operator)).map(|r| r.instruction.as_str());
    Ok(distinct(instructions.flat_map(trainer::data::words)))
}

/// The words of `instruction` that none of `trained` (a policy's training instructions'
/// words) has, in order: where a language-conditioned policy cannot get credit from words.
fn new_words(instruction: &str, trained: &[String]) -> Vec<String> {
    distinct(trainer::data::words(instruction).filter(|w| !trained.contains(w)))
}

/// `words` without repeats, in the order they first come.
fn distinct(words: impl Iterator<Item = String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for w in words {
        if !out.contains(&w) {
            out.push(w);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_instructions_new_words_are_those_no_training_instruction_has() {
        let vocabulary: Vec<String> = ["push", "the", "red", "block", "to", "left"].map(String::from).to_vec();
        assert_eq!(super::new_words("Push the white bowl to the left, the bowl!", &vocabulary), ["white", "bowl"]);
        assert!(super::new_words("push the red block to the left", &vocabulary).is_empty());
    }

    use sim_workers::EpisodeJob;
    use sim_workers::OperatorKind;
    use sim_workers::Split;

    #[test]
    fn the_record_version_is_the_kinds_task_key_version() {
        assert_eq!(protocol::spec::kind_version("eval"), super::EVAL_VERSION);
    }

    #[test]
    fn settings_are_what_differs_from_the_named_configuration() {
        use crate::rollout::settings_of;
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
