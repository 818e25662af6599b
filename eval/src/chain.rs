//! The `chain` task kind: long-horizon activities as chains of the suite's tasks, the
//! paper's Table 2.
//!
//! A stage lists `train` stages as inputs (the policies) and `activities` (names of the
//! suite's `[activities]`, or inline `{ name, description, level, steps? }`), planned by its
//! `planner` (the built-in table by default, or an OpenAI-compatible chat endpoint; see
//! [`crate::planner`]). Its episodes are every (activity, seed) of seeds
//! `seed_start..seed_start + episodes`, sharded over its tasks. For each episode the worker
//! draws one table with every step's objects ([`SceneSpec::sample_chain`]) and, for every
//! policy: for each step, generates the human video from the step's first frame (for the
//! first step the scene as drawn, the same video for every policy; later, the last frame
//! of the previous step's rollout after the arm has retracted), runs the policy on it, and
//! stops at the first failed step. Output: `chain.json`, one record per policy and episode
//! with every step's outcome, and animated previews of the first `previews` episodes.

use std::time::Instant;

use sim_workers::{SceneSpec, Split, Suite};

use crate::eval::{EvalMetrics, side_by_side};
use crate::placement::Placement;
use crate::planner::{ActivityRequest, Plan};
use crate::rollout::{Resized, RolloutTiming, Videos, inputs_of, load_policies, rollout};
use datagen::{view, with_renderer};
use protocol::stage::{ChainParams, Stage};
use worker::{Executor, Output, TaskContext};

pub use protocol::records::{CHAIN_FORMAT, CHAIN_VERSION, ChainRecord, ChainShard, StepRecord};

/// A stage's activities: those it names, or every activity of the suite.
pub fn activity_requests(p: &ChainParams, suite: &Suite) -> Result<Vec<ActivityRequest>, String> {
    match &p.activities {
        None => Ok(suite.activities.keys().cloned().map(ActivityRequest::Named).collect()),
        Some(list) if list.is_empty() => Err("`activities` is empty; name at least one activity".into()),
        Some(list) => Ok(list.clone()),
    }
}

/// `chain`: long-horizon activities, step by step, for every input policy.
pub struct Chain {
    suite: Suite,
    metrics: EvalMetrics,
}

impl Chain {
    /// With the task suite and the evaluation's metrics.
    pub fn new(suite: Suite, metrics: EvalMetrics) -> Self {
        Chain { suite, metrics }
    }
}

impl Executor for Chain {
    fn kind(&self) -> &str {
        "chain"
    }

    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, String> {
        let Stage::Chain(p) = &ctx.stage else { return Err(ctx.not_mine("chain")) };
        let requests = activity_requests(p, &self.suite)?;
        let planner = &p.planner;
        let activities = planner.plan_all(&self.suite, &requests)?;
        let (start, previews) = (p.seed_start, p.previews as usize);
        let view = view(&p.rollouts.view);
        let end = start.checked_add(p.episodes).ok_or("`seed_start` + `episodes` overflow")?;
        let all: Vec<(usize, u64)> = (0..activities.len()).flat_map(|a| (start..end).map(move |s| (a, s))).collect();
        if all.is_empty() {
            return Err("no chain episodes: `episodes` is 0".into());
        }
        let (shard, shards) = (ctx.lease.task.shard as usize, ctx.lease.shards.max(1) as usize);
        let mine: Vec<(usize, u64)> =
            all.into_iter().enumerate().filter(|(i, _)| i % shards == shard).map(|(_, j)| j).collect();
        let policies = load_policies(ctx, &self.suite)?;
        let placement = Placement::from_params(ctx, &p.rollouts.placement);
        let mut videos = Videos::from_params(ctx, &self.suite, &p.rollouts.video, view);
        let mut records = Vec::new();
        let mut outputs = Vec::new();
        let total = mine.len() * policies.len();
        for (e, &(a, seed)) in mine.iter().enumerate() {
            let activity = &activities[a];
            let split = Split::Eval(activity.level);
            let scene = SceneSpec::sample_chain(&self.suite, &activity.steps, split, seed)
                .map_err(|err| format!("activity `{}` seed {seed}: {err}", activity.name))?;
            // The first step's video is the same for every policy (matched comparisons).
            let first_video = videos.generate(&self.suite, &scene, video_seed(&activity.name, 0, seed))?;
            let first_resized = Resized::new(&first_video, &policies)?;
            for (k, (info, policy)) in policies.iter().enumerate() {
                let mut spec = scene.clone();
                let mut steps = Vec::new();
                let mut preview_frames = Vec::new();
                let keep_preview = e < previews;
                for (i, task) in activity.steps.iter().enumerate() {
                    let t = Instant::now();
                    let (video, resized) = if i == 0 {
                        (None, None)
                    } else {
                        let v = videos.generate(&self.suite, &spec, video_seed(&activity.name, i, seed))?;
                        let r = Resized::new(&v, &policies)?;
                        (Some(v), Some(r))
                    };
                    let video_ref = video.as_ref().unwrap_or(&first_video);
                    let frames = resized.as_ref().unwrap_or(&first_resized).for_policy(policy)?;
                    let mut timing = RolloutTiming::default();
                    let mut actor = placement.actor(
                        info,
                        policy,
                        (frames, &spec.instruction),
                        trainer::Decode::Mode,
                        &mut timing,
                    )?;
                    let mut robot = Vec::new();
                    let (outcome, mut env) = rollout(
                        &self.suite,
                        &spec,
                        actor.as_mut(),
                        inputs_of(policy),
                        view,
                        keep_preview.then_some(&mut robot),
                        None,
                        Some(&self.metrics.inference_seconds),
                        &mut timing,
                    )
                    .map_err(|err| {
                        format!("{} on activity {} step {i} ({task}) seed {seed}: {err}", info.policy, activity.name)
                    })?;
                    if keep_preview {
                        preview_frames.extend(side_by_side(&video_ref.frames, &robot));
                    }
                    steps.push(StepRecord {
                        task: task.clone(),
                        success: outcome.success,
                        steps: outcome.steps,
                        reason: outcome.reason,
                        plausibility: video_ref.plausibility,
                        wall_s: t.elapsed().as_secs_f64(),
                        closest_cm: outcome.closest_cm(),
                        end_cm: Some(outcome.end_cm()),
                    });
                    let Some(next) = activity.steps.get(i + 1).filter(|_| outcome.success) else { break };
                    // The next step starts where this one left things, once the arm is out of
                    // the way: its first frame is this step's last.
                    env.retract().map_err(|err| err.to_string())?;
                    if keep_preview {
                        let last = with_renderer(&mut env, view, |r, env| {
                            r.render(env.data_mut()).map_err(|e| e.to_string())
                        })?;
                        preview_frames.push(sim_workers::preview::hstack(&[&last, &last]));
                    }
                    spec = spec
                        .continued(&self.suite, next, env.scene_state())
                        .map_err(|err| format!("activity `{}` seed {seed}: {err}", activity.name))?;
                }
                let completed = steps.iter().take_while(|s| s.success).count() as u32;
                let preview = if preview_frames.is_empty() {
                    None
                } else {
                    let name = format!("chain-{}-{}-{:06}.png", info.policy, activity.name, seed);
                    let path = ctx.workdir.join(&name);
                    sim_workers::preview::write_apng(&path, &preview_frames, 4).map_err(|e| e.to_string())?;
                    let id = worker::transfer::hash_file(&path)?;
                    outputs.push(path.into());
                    Some(id.to_string())
                };
                let done = e * policies.len() + k + 1;
                ctx.progress(
                    done as f64 / total as f64,
                    &format!(
                        "{done}/{total}: {} {} seed {seed}: {completed}/{} steps",
                        info.policy,
                        activity.name,
                        activity.steps.len()
                    ),
                );
                records.push(ChainRecord {
                    policy: info.policy.clone(),
                    variant: info.variant.clone(),
                    activity: activity.name.clone(),
                    level: activity.level.to_string(),
                    seed,
                    steps,
                    completed,
                    preview,
                });
            }
        }
        let out = ChainShard {
            version: CHAIN_VERSION,
            format: CHAIN_FORMAT.into(),
            generator: videos.generator_id,
            planner: planner.describe(),
            activities,
            policies: policies.into_iter().map(|(i, _)| i).collect(),
            episodes: records,
        };
        let text = serde_json::to_vec_pretty(&out).map_err(|e| e.to_string())?;
        // The records last: the report finds them as the last output.
        outputs.push(ctx.output("chain.json", &text)?);
        Ok(outputs)
    }
}

/// The generation seed of step `step` of an activity's episode `seed`.
fn video_seed(activity: &str, step: usize, seed: u64) -> u64 {
    protocol::rng::fnv1a(format!("chain-gen/{activity}/{step}/{seed}").as_bytes())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_record_version_is_the_kinds_task_key_version() {
        assert_eq!(protocol::spec::kind_version("chain"), super::CHAIN_VERSION);
    }
}
