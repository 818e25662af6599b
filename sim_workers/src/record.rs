//! Running and recording episodes, one at a time or many in parallel (one renderer per
//! thread, threads named `g2a-sim-N`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::env::{EndReason, Env};
use crate::episode::{Episode, EpisodeInfo, EpisodeResult, FORMAT_VERSION, RecordedAction};
use crate::error::SimError;
use crate::operator::{Operator, OperatorKind};
use crate::render::{Frame, RenderQuality, Renderer};
use crate::scene::{CAMERA_FOVY_DEG, SceneSpec};
use crate::suite::{Split, Suite};
use crate::tracks::SimTruth;

/// Which episode to run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeJob {
    /// Task name.
    pub task: String,
    /// Split or level.
    pub split: Split,
    /// Scene seed.
    pub seed: u64,
    /// Demonstrator.
    pub operator: OperatorKind,
}

impl EpisodeJob {
    /// The file name the episode is recorded under.
    pub fn file_name(&self) -> String {
        format!("{}_{}_{}_{:06}.mcap", self.task, self.split, self.operator.as_str(), self.seed)
    }
}

/// Image size and quality of recordings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordSettings {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Shadows and multisampling.
    pub quality: RenderQuality,
}

impl Default for RecordSettings {
    fn default() -> Self {
        RecordSettings { width: 128, height: 128, quality: RenderQuality::default() }
    }
}

/// Time spent per part of an episode, for benchmarks.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpisodeTiming {
    /// Scene sampling, MJCF compilation and renderer preparation, seconds.
    pub setup_secs: f64,
    /// Physics and control, seconds.
    pub physics_secs: f64,
    /// Rendering, seconds.
    pub render_secs: f64,
}

/// Runs one episode with `op` and returns it recorded in memory.
pub fn run_episode(
    suite: &Suite,
    job: &EpisodeJob,
    op: &mut dyn Operator,
    renderer: &mut Option<Renderer>,
    settings: RecordSettings,
) -> Result<(Episode, EpisodeTiming), SimError> {
    run_episode_with_truth(suite, job, op, renderer, settings, false).map(|(e, t, _)| (e, t))
}

/// Runs one episode and, when `truth` is set, also keeps the simulator state behind each
/// observation frame (depth, segmentation, body poses, camera) for exact robot tracks.
pub fn run_episode_with_truth(
    suite: &Suite,
    job: &EpisodeJob,
    op: &mut dyn Operator,
    renderer: &mut Option<Renderer>,
    settings: RecordSettings,
    truth: bool,
) -> Result<(Episode, EpisodeTiming, Option<SimTruth>), SimError> {
    let mut timing = EpisodeTiming::default();
    let t0 = Instant::now();
    let spec = SceneSpec::sample(suite, &job.task, job.split, job.seed)?;
    let mut env = Env::new(suite, spec)?;
    let r = Renderer::front_in(renderer, env.model(), settings.width, settings.height, settings.quality)?;
    timing.setup_secs = t0.elapsed().as_secs_f64();

    let t = Instant::now();
    let first_frame = r.render(env.data_mut())?;
    timing.render_secs += t.elapsed().as_secs_f64();
    let t = Instant::now();
    env.unstow()?;
    timing.physics_secs += t.elapsed().as_secs_f64();

    let cam = env.model().name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_CAMERA, "front").unwrap_or(0);
    let mut tr = truth.then(|| SimTruth::for_env(&env, settings.width, settings.height));
    let observe = |env: &mut Env, r: &mut Renderer, tr: &mut Option<SimTruth>| -> Result<Frame, SimError> {
        let frame = r.render(env.data_mut())?;
        if let Some(tr) = tr.as_mut() {
            let seen = r.render_depth_seg(env.data_mut())?;
            tr.push(env, seen, (env.data().cam_xpos()[cam], env.data().cam_xmat()[cam]));
        }
        Ok(frame)
    };
    let (mut frames, mut states, mut poses, mut actions) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let reason = loop {
        let t = Instant::now();
        frames.push(observe(&mut env, r, &mut tr)?);
        timing.render_secs += t.elapsed().as_secs_f64();
        states.push(env.robot_state());
        poses.push(env.body_poses());
        let t = Instant::now();
        let action = op.act(&env);
        let delta = suite.action.clip(&action.delta)?;
        let tokens = suite.action.encode(&delta)?;
        let outcome = env.step(&action)?;
        timing.physics_secs += t.elapsed().as_secs_f64();
        actions.push(RecordedAction {
            delta,
            tokens,
            gripper_closed: action.gripper_closed,
            terminate: action.terminate,
        });
        if let Some(reason) = outcome.done {
            break reason;
        }
    };
    // The step that completed the task is the one a policy should learn to end on.
    if reason == EndReason::Success
        && let Some(last) = actions.last_mut()
    {
        last.terminate = true;
    }
    let t = Instant::now();
    frames.push(observe(&mut env, r, &mut tr)?);
    timing.render_secs += t.elapsed().as_secs_f64();
    states.push(env.robot_state());
    poses.push(env.body_poses());

    let info = EpisodeInfo {
        format_version: FORMAT_VERSION,
        scene: env.spec().clone(),
        operator: job.operator.as_str().to_string(),
        control_hz: suite.control_hz,
        width: r.width(),
        height: r.height(),
        quality: r.quality(),
        camera_fovy_deg: CAMERA_FOVY_DEG,
        camera_pos: env.data().cam_xpos()[cam],
        camera_xmat: env.data().cam_xmat()[cam],
        action_space: suite.action.clone(),
    };
    let result = EpisodeResult {
        success: reason == EndReason::Success,
        steps: env.steps(),
        reason,
        physics_steps: env.physics_steps(),
    };
    Ok((Episode { info, first_frame, frames, states, poses, actions, result }, timing, tr))
}

/// The outcome of one recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// The job.
    pub job: EpisodeJob,
    /// Where it was written.
    pub path: PathBuf,
    /// Its result.
    pub result: EpisodeResult,
    /// Where the time went.
    pub timing: EpisodeTiming,
}

/// Records `jobs` into `out_dir` on `threads` threads, each with its own renderer. Calls
/// `progress` after each episode. Stops at the first error; files already written stay
/// (each is complete), and no partial file is left behind.
pub fn record_many(
    suite: &Suite,
    jobs: &[EpisodeJob],
    out_dir: &Path,
    settings: RecordSettings,
    threads: usize,
    progress: &(dyn Fn(&Recorded) + Sync),
) -> Result<Vec<Recorded>, SimError> {
    std::fs::create_dir_all(out_dir).map_err(|e| SimError::Io {
        what: "creating the output folder".into(),
        path: out_dir.to_path_buf(),
        cause: e,
    })?;
    let work = |renderer: &mut Option<Renderer>, job: &EpisodeJob| {
        let mut op = job.operator.build(job.seed);
        let (episode, timing) = run_episode(suite, job, op.as_mut(), renderer, settings)?;
        let path = out_dir.join(job.file_name());
        episode.write(&path)?;
        Ok(Recorded { job: job.clone(), path, result: episode.result, timing })
    };
    crate::pool::run_jobs(jobs, threads, "g2a-sim", &|| None, &work, progress)
}
