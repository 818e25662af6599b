//! The simulator benchmark: raw physics steps/s, rendered frames/s at two sizes, and
//! expert episodes/s per core. Reports medians over repeats, since this machine is shared.

use std::time::Instant;

use sim_workers::env::Env;
use sim_workers::error::SimError;
use sim_workers::operator::OperatorKind;
use sim_workers::record::{EpisodeJob, RecordSettings, run_episode};
use sim_workers::render::{RenderQuality, Renderer};
use sim_workers::scene::SceneSpec;
use sim_workers::suite::{Split, Suite};

/// Benchmark figures (medians).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SimBench {
    /// Physics steps per second on a tabletop scene, arm holding still.
    pub physics_steps_per_sec: f64,
    /// Control steps per second (200 physics sub-steps and IK each), no rendering.
    pub control_steps_per_sec: f64,
    /// Rendered frames per second at 128x128, shadows off, one physics step between frames.
    pub frames_per_sec_128: f64,
    /// The same at 224x224.
    pub frames_per_sec_224: f64,
    /// The same at 128x128 with shadows and 4x multisampling on.
    pub frames_per_sec_128_shadows: f64,
    /// Recorded expert episodes per second on one core (128x128, all tasks in turn).
    pub expert_episodes_per_sec: f64,
    /// Mean control steps per benchmarked episode.
    pub mean_episode_steps: f64,
    /// Share of episode time in physics and control.
    pub physics_share: f64,
    /// Share of episode time in rendering.
    pub render_share: f64,
    /// Repeats each figure is the median of.
    pub repeats: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn frames_per_sec(env: &mut Env, size: u32, quality: RenderQuality, frames: u32) -> Result<f64, SimError> {
    let mut r = Renderer::new(env.model(), "front", size, size, quality)?;
    r.render(env.data_mut())?;
    let t = Instant::now();
    for _ in 0..frames {
        env.data_mut().step();
        r.render(env.data_mut())?;
    }
    Ok(f64::from(frames) / t.elapsed().as_secs_f64())
}

/// Runs the benchmark; `scale` multiplies the work (1 = about half a minute here).
pub fn run(suite: &Suite, repeats: usize, scale: u32) -> Result<SimBench, SimError> {
    let repeats = repeats.max(1);
    let scale = scale.max(1);
    let spec = SceneSpec::sample(suite, "block_on_mat", Split::Train, 1)?;
    let mut env = Env::new(suite, spec.clone())?;
    env.unstow()?;
    let (mut phys, mut ctrl, mut f128, mut f224, mut fsh) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..repeats {
        let n = 20_000 * scale;
        let t = Instant::now();
        for _ in 0..n {
            env.data_mut().step();
        }
        phys.push(f64::from(n) / t.elapsed().as_secs_f64());

        let mut e = Env::new(suite, spec.clone())?;
        e.unstow()?;
        let hold = protocol::Action { delta: vec![0.0; 4], gripper_closed: false, terminate: false };
        let steps = 20 * scale;
        let t = Instant::now();
        for _ in 0..steps {
            e.step(&hold)?;
        }
        ctrl.push(f64::from(steps) / t.elapsed().as_secs_f64());

        f128.push(frames_per_sec(&mut env, 128, RenderQuality::default(), 200 * scale)?);
        f224.push(frames_per_sec(&mut env, 224, RenderQuality::default(), 200 * scale)?);
        fsh.push(frames_per_sec(&mut env, 128, RenderQuality { shadows: true, multisample: true }, 30 * scale)?);
    }

    let tasks: Vec<&str> = suite.tasks.iter().map(|t| t.name.as_str()).collect();
    let mut renderer = None;
    let (mut eps, mut steps, mut physics, mut render) = (vec![], 0u64, 0.0, 0.0);
    let mut count = 0u64;
    for rep in 0..repeats {
        let t = Instant::now();
        let mut n = 0u32;
        for (i, task) in tasks.iter().enumerate() {
            let split = suite.memberships(task).into_iter().next().unwrap_or(Split::Train);
            let job = EpisodeJob {
                task: task.to_string(),
                split,
                seed: (rep * 1000 + i) as u64,
                operator: OperatorKind::Expert,
            };
            let mut op = job.operator.build(job.seed);
            let (ep, timing) = run_episode(suite, &job, op.as_mut(), &mut renderer, RecordSettings::default())?;
            // Include the MCAP encoding: it is part of recording an episode.
            let _bytes = ep.to_mcap(std::path::Path::new("bench"))?;
            steps += u64::from(ep.result.steps);
            physics += timing.physics_secs;
            render += timing.render_secs;
            n += 1;
            count += 1;
        }
        eps.push(f64::from(n) / t.elapsed().as_secs_f64());
    }
    let total = physics + render;
    Ok(SimBench {
        physics_steps_per_sec: median(phys),
        control_steps_per_sec: median(ctrl),
        frames_per_sec_128: median(f128),
        frames_per_sec_224: median(f224),
        frames_per_sec_128_shadows: median(fsh),
        expert_episodes_per_sec: median(eps),
        mean_episode_steps: steps as f64 / count.max(1) as f64,
        physics_share: physics / total,
        render_share: render / total,
        repeats,
    })
}

/// Success of a demonstrator on one task over a range of seeds.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TaskSuccess {
    /// Task name.
    pub task: String,
    /// The split or level the seeds were drawn in.
    pub split: String,
    /// Successful episodes.
    pub successes: u32,
    /// Episodes run.
    pub episodes: u32,
    /// Mean control steps per episode.
    pub mean_steps: f64,
}

/// Runs `operator` on every task (in each task's first split) for `seeds`, without
/// rendering, on `threads` threads; results are sorted by task order in the suite.
pub fn operator_success(
    suite: &Suite,
    seeds: std::ops::Range<u64>,
    operator: OperatorKind,
    threads: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<TaskSuccess>, SimError> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let jobs: Vec<(usize, Split, u64)> = suite
        .tasks
        .iter()
        .enumerate()
        .flat_map(|(i, t)| {
            let split = if operator == OperatorKind::Teleop && suite.teleop.tasks.contains(&t.name) {
                Split::Teleop
            } else {
                suite.memberships(&t.name).into_iter().next().unwrap_or(Split::Train)
            };
            seeds.clone().map(move |s| (i, split, s))
        })
        .collect();
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<(usize, Split, bool, u32)>> = Mutex::new(Vec::new());
    let failure: Mutex<Option<SimError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| {
                while let Some(&(i, split, seed)) = jobs.get(next.fetch_add(1, Ordering::SeqCst)) {
                    let run = || -> Result<(bool, u32), SimError> {
                        let spec = SceneSpec::sample(suite, &suite.tasks[i].name, split, seed)?;
                        let mut env = Env::new(suite, spec)?;
                        env.unstow()?;
                        let mut op = operator.build(seed);
                        loop {
                            let a = op.act(&env);
                            if let Some(r) = env.step(&a)?.done {
                                return Ok((r == sim_workers::env::EndReason::Success, env.steps()));
                            }
                        }
                    };
                    match run() {
                        Ok((ok, steps)) => {
                            if let Ok(mut o) = out.lock() {
                                o.push((i, split, ok, steps));
                            }
                            progress();
                        }
                        Err(e) => {
                            if let Ok(mut f) = failure.lock() {
                                f.get_or_insert(e);
                            }
                            return;
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    let out = out.into_inner().unwrap_or_default();
    Ok(suite
        .tasks
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            let rows: Vec<_> = out.iter().filter(|r| r.0 == i).collect();
            let first = rows.first()?;
            let n = rows.len() as u32;
            Some(TaskSuccess {
                task: t.name.clone(),
                split: first.1.to_string(),
                successes: rows.iter().filter(|r| r.2).count() as u32,
                episodes: n,
                mean_steps: rows.iter().map(|r| f64::from(r.3)).sum::<f64>() / f64::from(n),
            })
        })
        .collect())
}

/// Generation and tracking figures (medians).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DataBench {
    /// Generated human videos per second on one core (32 frames at 128x128, all tasks).
    pub videos_per_sec: f64,
    /// Generated video frames per second on one core.
    pub video_frames_per_sec: f64,
    /// The same with the simulator truth for exact tracks (depth and segmentation per frame).
    pub videos_with_truth_per_sec: f64,
    /// Exact-track point-frames per second.
    pub exact_point_frames_per_sec: f64,
    /// Lucas-Kanade point-frames per second (rayon over this machine's cores).
    pub lk_point_frames_per_sec: f64,
    /// Lucas-Kanade median error against exact tracks, pixels (uniform queries).
    pub lk_median_px: f64,
    /// Its 90th percentile, pixels.
    pub lk_p90_px: f64,
    /// Share of exactly visible samples LK kept.
    pub lk_kept: f64,
    /// Repeats.
    pub repeats: usize,
}

/// Benchmarks the human-video generator and the trackers.
pub fn data(suite: &Suite, repeats: usize) -> Result<DataBench, SimError> {
    use sim_workers::human::{GenerationRequest, SimHumanConfig, SimHumanGenerator, prompt_for};
    use sim_workers::lk::LucasKanade;
    use sim_workers::tracks::{Tracker, exact_tracks, sample_queries, track_error};
    let repeats = repeats.max(1);
    let mut g = SimHumanGenerator::new(suite.clone(), SimHumanConfig::default());
    let tasks: Vec<(String, Split)> = suite
        .tasks
        .iter()
        .map(|t| (t.name.clone(), suite.memberships(&t.name).into_iter().next().unwrap_or(Split::Train)))
        .collect();
    let (mut vps, mut vtps, mut eps, mut lps) = (vec![], vec![], vec![], vec![]);
    let (mut med, mut p90, mut kept) = (vec![], vec![], vec![]);
    let frames = 32u32;
    for rep in 0..repeats {
        let mut reqs = Vec::new();
        for (i, (task, split)) in tasks.iter().enumerate() {
            let spec = SceneSpec::sample(suite, task, *split, (rep * 100 + i) as u64)?;
            reqs.push(GenerationRequest {
                first_frame: g.first_frame(&spec)?,
                prompt: prompt_for(&spec.instruction),
                seed: rep as u64,
                frames,
                fps: 8.0,
                scene: Some(spec),
            });
        }
        let t = Instant::now();
        for r in &reqs {
            g.generate_with_truth(r, false)?;
        }
        vps.push(reqs.len() as f64 / t.elapsed().as_secs_f64());
        let t = Instant::now();
        let mut made = Vec::new();
        for r in reqs.iter().take(4) {
            made.push(g.generate_with_truth(r, true)?);
        }
        vtps.push(made.len() as f64 / t.elapsed().as_secs_f64());
        let mut rng = sim_workers::rng::SimRng::new(rep as u64, "bench-queries");
        let (mut exact_secs, mut lk_secs, mut samples) = (0.0, 0.0, 0usize);
        for (video, truth) in &made {
            let Some(truth) = truth else { continue };
            let q = sample_queries(&truth.depth_seg[0], truth.width, truth.height, &[], 0.0, 256, &mut rng);
            let t = Instant::now();
            let exact = exact_tracks(truth, &q).map_err(|e| SimError::Render(e.to_string()))?;
            exact_secs += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let lk = LucasKanade::default().track(&video.frames, &q).map_err(|e| SimError::Render(e.to_string()))?;
            lk_secs += t.elapsed().as_secs_f64();
            samples += q.len() * video.frames.len();
            if let Some((m, p, k)) = track_error(&lk, &exact, 0.0) {
                med.push(m);
                p90.push(p);
                kept.push(k);
            }
        }
        eps.push(samples as f64 / exact_secs);
        lps.push(samples as f64 / lk_secs);
    }
    let v = median(vps);
    Ok(DataBench {
        videos_per_sec: v,
        video_frames_per_sec: v * f64::from(frames),
        videos_with_truth_per_sec: median(vtps),
        exact_point_frames_per_sec: median(eps),
        lk_point_frames_per_sec: median(lps),
        lk_median_px: median(med),
        lk_p90_px: median(p90),
        lk_kept: median(kept),
        repeats,
    })
}
