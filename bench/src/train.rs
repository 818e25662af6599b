//! The trainer's benchmark: training samples/s and inference actions/s at batch 1 and 32,
//! at each thread count asked, against the host's tuned single-precision matrix multiply
//! measured in the same run ([`crate::sgemm`]: the `gemm` crate that `flex` calls, and
//! OpenBLAS where it is installed). Figures are medians over repeats; FLOPs are counted
//! analytically (matrix multiplies only, attention included: 2 per multiply-add; a training
//! step counts as 3 forward passes).

use std::time::Instant;

use burn::tensor::{Distribution, Tensor};
use serde::Serialize;

use crate::sgemm::{self, median};
use trainer::TrainError;
use trainer::config::{Conditioning, ModelConfig, TrainerConfig, Variant};
use trainer::policy::Policy;
use trainer::train::{Observer, StepReport, TrainRun, inference_device, train};

/// What the benchmark measured.
#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    /// Configuration name.
    pub config: String,
    /// The backend (`G2A_DEVICE`, `flex` unset).
    pub backend: String,
    /// Samples per optimizer step.
    pub batch: usize,
    /// Consecutive samples an episode in a batch (`train.episode_samples`).
    pub episode_samples: usize,
    /// Steps timed.
    pub steps: u64,
    /// Forward GFLOP per training sample.
    pub forward_gflop_per_sample: f64,
    /// Parameters at inference.
    pub inference_params: usize,
    /// The yardstick: each library's rate at each thread count, at 1024^3 and at the model's
    /// own shapes.
    pub sgemm: Vec<sgemm::Rate>,
    /// Why OpenBLAS is not in the yardstick, where it is not.
    pub openblas_missing: Option<String>,
    /// One row a thread count.
    pub runs: Vec<ThreadsRun>,
    /// Peak resident memory of the whole benchmark, bytes (`VmHWM`; 0 where unknown).
    pub peak_resident_bytes: u64,
    /// The training's estimated peak ([`trainer::memory::training_bytes`]), bytes.
    pub estimated_training_bytes: f64,
}

/// Training and inference on one thread count.
#[derive(Debug, Clone, Serialize)]
pub struct ThreadsRun {
    /// Threads of the run's pool.
    pub threads: usize,
    /// Median seconds per training step.
    pub step_seconds: f64,
    /// Training samples per second (batch / median step time).
    pub train_samples_per_s: f64,
    /// Achieved training GFLOP/s.
    pub train_gflops: f64,
    /// `train_gflops` as a share of the fastest 1024^3 sgemm on as many threads.
    pub train_share_of_sgemm: f64,
    /// Actions per second at batch 1 (one environment), conditioning cached.
    pub act_per_s_batch1: f64,
    /// Actions per second at batch 32 (32 environments at once).
    pub act_per_s_batch32: f64,
    /// Achieved inference GFLOP/s at batch 32.
    pub act_gflops_batch32: f64,
    /// `act_gflops_batch32` as a share of the fastest 1024^3 sgemm on as many threads.
    pub act_share_of_sgemm: f64,
    /// Seconds to encode one video's conditioning (once per episode).
    pub condition_seconds: f64,
    /// The backend's own f32 matrix-multiply rate on 512 x 512 matrices, GFLOP/s.
    pub backend_matmul_gflops: f64,
    /// Share of the training run spent waiting for batches.
    pub data_wait_share: f64,
    /// Median seconds to take the norm of all gradients together (every step does, for
    /// its history and the gradient-norm gauge).
    pub grad_norm_seconds: f64,
}

fn linear(tokens: usize, fan_in: usize, fan_out: usize) -> f64 {
    2.0 * (tokens * fan_in * fan_out) as f64
}

/// FLOPs of pre-norm transformer layers over `s` tokens of width `d`.
fn transformer(s: usize, d: usize, ratio: usize, layers: usize) -> f64 {
    layers as f64 * (linear(s, d, 3 * d) + linear(s, d, d) + 2.0 * linear(s, d, d * ratio) + 4.0 * (s * s * d) as f64)
}

fn resampler(m: &ModelConfig, frames: usize) -> f64 {
    let (d, n) = (m.width, m.latents);
    let s = frames * m.frame_tokens() + n;
    m.resampler_layers as f64
        * (linear(n, d, d)
            + 2.0 * linear(s, d, d)
            + linear(n, d, d)
            + 4.0 * (n * s * d) as f64
            + 2.0 * linear(n, d, d * m.mlp_ratio))
}

/// FLOPs of chi over one frame.
fn vit_frame(m: &ModelConfig) -> f64 {
    let (p, tokens) = (m.patches(), m.frame_tokens());
    let stem: f64 = m.keypoint_layers().into_iter().map(|(at, inputs, outputs)| linear(at, inputs, outputs)).sum();
    let keypoint = if m.keypoints > 0 { linear(1, 2 * m.keypoints, m.width) } else { 0.0 };
    linear(p, 3 * m.patch * m.patch, m.width)
        + stem
        + keypoint
        + transformer(tokens, m.width, m.mlp_ratio, m.vit_layers)
}

/// FLOPs of the policy transformer and its action heads over one sample's tokens.
fn policy_head(m: &ModelConfig, conditioning: Conditioning) -> f64 {
    let cond_tokens = if conditioning == Conditioning::Language { m.text_tokens } else { m.latents };
    let s = cond_tokens + m.latents + m.chunk;
    transformer(s, m.width, m.mlp_ratio, m.policy_layers) + linear(m.chunk, m.width, 256 * 8)
}

/// Forward FLOPs of one sample (policy, and the track heads when `tracks`), of `group` that
/// share their episode's encoded images (`train.episode_samples`; 1 at inference).
pub fn forward_flops(m: &ModelConfig, conditioning: Conditioning, tracks: bool, group: usize) -> f64 {
    let p = m.frame_tokens();
    let d = m.width;
    let mut f = m.frames_per_sample(conditioning, group) * vit_frame(m) + resampler(m, m.history);
    f += match conditioning {
        Conditioning::Language => transformer(m.text_tokens, d, m.mlp_ratio, 1),
        _ => resampler(m, m.cond_frames(conditioning)),
    } / group as f64;
    f += policy_head(m, conditioning);
    if tracks {
        let sg = m.track_points + p + m.latents;
        f += 2.0 * transformer(sg, d, m.mlp_ratio, m.track_layers);
    }
    f
}

/// The backend's matrix-multiply rate: median of `repeats` 512 x 512 x 512 products.
pub fn matmul_gflops(repeats: usize) -> Result<f64, TrainError> {
    let device = inference_device()?;
    let n = 512;
    let a = Tensor::<2>::random([n, n], Distribution::Default, &device);
    let b = Tensor::<2>::random([n, n], Distribution::Default, &device);
    let _ = a.clone().matmul(b.clone()).into_data();
    let times: Vec<f64> = (0..repeats)
        .map(|_| {
            let t = Instant::now();
            let _ = a.clone().matmul(b.clone()).into_data();
            t.elapsed().as_secs_f64()
        })
        .collect();
    Ok(2.0 * (n * n * n) as f64 / median(times) / 1e9)
}

struct StepTimes {
    last: Instant,
    times: Vec<f64>,
}

impl Observer for StepTimes {
    fn step(&mut self, _: &StepReport) -> bool {
        self.times.push(self.last.elapsed().as_secs_f64());
        self.last = Instant::now();
        true
    }
    fn checkpoint(&mut self, _: &std::path::Path, _: u64) -> Result<(), trainer::TrainError> {
        self.last = Instant::now();
        Ok(())
    }
}

/// The process's peak resident memory, bytes (Linux's `VmHWM`; 0 elsewhere).
pub fn peak_resident_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

/// Inference FLOPs of one action in a rollout: the conditioning is encoded once an episode and
/// each frame once (the k - 1 others of a history were encoded at earlier steps), so one new
/// frame through chi, then Phi_r and the policy.
fn act_flops(m: &ModelConfig, conditioning: Conditioning) -> f64 {
    vit_frame(m) + resampler(m, m.history) + policy_head(m, conditioning)
}

/// Runs the benchmark for `config` (variant `gen2act`) on synthetic demos at each of
/// `threads` (0: every core): the yardstick, then `steps` training steps and `repeats`
/// inference calls at each batch size.
pub fn run(
    config: &TrainerConfig,
    steps: u64,
    repeats: usize,
    threads: &[usize],
    dir: &std::path::Path,
) -> Result<TrainBench, TrainError> {
    let cores = trainer::train::threads_for(1);
    let threads: Vec<usize> = threads.iter().map(|&t| if t == 0 { cores } else { t }).collect();
    let mut cfg = config.clone();
    cfg.train.steps = steps + 2;
    cfg.train.checkpoint_every = cfg.train.steps;
    cfg.train.warmup = 1;
    let m = cfg.model.clone();
    let variant = Variant::named("gen2act")?;
    if let Some(available) = trainer::memory::available_bytes() {
        trainer::memory::check_fits(&cfg, variant, available)?;
    }
    let (rates, openblas_missing) =
        sgemm::measure(&sgemm::model_shapes(&m, cfg.train.batch, cfg.train.episode_samples), &threads, repeats.max(3));
    let set = trainer::synthetic::demos(16, m.image, 24, 11);
    let fwd = forward_flops(&m, variant.conditioning, variant.track_loss, cfg.train.episode_samples);
    let mut runs = Vec::with_capacity(threads.len());
    let mut inference_params = 0;
    for &t in &threads {
        let limit = sgemm::best_square(&rates, t).map_or(f64::NAN, |r| r.gflops);
        let mut obs = StepTimes { last: Instant::now(), times: Vec::new() };
        let out = dir.join(format!("threads-{t}"));
        let summary = train(
            &TrainRun {
                config: &cfg,
                variant: "gen2act",
                mixture: &[],
                set: &set,
                out_dir: &out,
                resume: None,
                threads: t,
            },
            &mut obs,
        )?;
        // The first two steps warm caches and the prefetch queue.
        let step_seconds = median(obs.times.iter().skip(2).copied().collect());
        let mut policy = Policy::load(&summary.checkpoint)?;
        policy.set_threads(t)?;
        inference_params = policy.num_params();
        let (condition_seconds, act1, act32, backend_matmul_gflops, grad_norm_seconds) =
            time_inference(&policy, &set, &cfg, t, repeats)?;
        let samples = cfg.train.batch as f64 / step_seconds;
        let train_gflops = 3.0 * fwd * samples / 1e9;
        let act_gflops_batch32 = act_flops(&m, variant.conditioning) * act32 / 1e9;
        runs.push(ThreadsRun {
            threads: t,
            step_seconds,
            train_samples_per_s: samples,
            train_gflops,
            train_share_of_sgemm: train_gflops / limit,
            act_per_s_batch1: act1,
            act_per_s_batch32: act32,
            act_gflops_batch32,
            act_share_of_sgemm: act_gflops_batch32 / limit,
            condition_seconds,
            backend_matmul_gflops,
            data_wait_share: summary.data_wait_share,
            grad_norm_seconds,
        });
    }
    Ok(TrainBench {
        config: cfg.name.clone(),
        backend: std::env::var("G2A_DEVICE").unwrap_or_else(|_| "flex".into()),
        batch: cfg.train.batch,
        episode_samples: cfg.train.episode_samples,
        steps,
        forward_gflop_per_sample: fwd / 1e9,
        inference_params,
        sgemm: rates,
        openblas_missing,
        runs,
        peak_resident_bytes: peak_resident_bytes(),
        estimated_training_bytes: trainer::memory::training_bytes(&cfg, variant),
    })
}

/// Inference on `threads` threads, each figure a median of `repeats`: seconds to condition a
/// policy on one episode, actions per second at batch 1 and 32, burn's matmul GFLOP/s, and
/// seconds of one gradient norm.
fn time_inference(
    policy: &Policy,
    set: &trainer::TrainSet,
    cfg: &TrainerConfig,
    threads: usize,
    repeats: usize,
) -> Result<(f64, f64, f64, f64, f64), TrainError> {
    let m = &cfg.model;
    // The policy computes on its own pool of `threads`; the backend's matmul and the gradient norm
    // on this one.
    let pool = trainer::train::thread_pool(threads, "bench")?;
    pool.install(|| {
        let d = &set.demos[0];
        let c = Instant::now();
        let cond = policy.condition(&d.video, &d.instruction)?;
        let condition_seconds = c.elapsed().as_secs_f64();
        // As in rollouts: each environment its own conditioning (so its own kept frame
        // tokens) and, at each call, its history one frame further along a stream of frames.
        // Each frame of the stream is made distinct (its index in its first bytes): the
        // synthetic square stops moving once it reaches its target, and a frame equal to one
        // already read would be served from the kept tokens without being encoded.
        let stream: Vec<trainer::Image> = set
            .demos
            .iter()
            .flat_map(|d| d.frames.iter().cloned())
            .enumerate()
            .map(|(j, mut frame)| {
                frame.rgb[..8].copy_from_slice(&(j as u64).to_le_bytes());
                frame
            })
            .collect();
        let k = m.history;
        let time_batch = |b: usize| -> Result<f64, TrainError> {
            let conds: Vec<trainer::EnvCondition> = (0..b).map(|_| cond.clone()).collect();
            let call = |n: usize| -> Result<(), TrainError> {
                let envs: Vec<(&[trainer::Image], &trainer::EnvCondition)> = conds
                    .iter()
                    .enumerate()
                    .map(|(e, c)| {
                        let start = (e * 7 + n) % (stream.len() - k);
                        (&stream[start..start + k], c)
                    })
                    .collect();
                policy.act(&envs).map(|_| ())
            };
            call(0)?;
            let mut times = Vec::with_capacity(repeats);
            for n in 1..=repeats {
                let t = Instant::now();
                call(n)?;
                times.push(t.elapsed().as_secs_f64());
            }
            Ok(b as f64 / median(times))
        };
        Ok::<_, TrainError>((
            condition_seconds,
            time_batch(1)?,
            time_batch(32)?,
            matmul_gflops(repeats.max(5))?,
            time_grad_norm(cfg, set, repeats.max(5))?,
        ))
    })
}

/// Median seconds of [`trainer::train::grad_norm`] over `repeats` calls on one step's gradients
/// of a fresh Gen2Act trainee.
fn time_grad_norm(cfg: &TrainerConfig, set: &trainer::TrainSet, repeats: usize) -> Result<f64, TrainError> {
    use trainer::train::{BatchTensors, forward_losses, grad_norm, init_trainee, train_device};
    let device = train_device()?;
    let variant = Variant::named("gen2act")?;
    let trainee = init_trainee(cfg, variant, set, &device);
    let mixture = trainer::data::Mixture::new(&set.demos, &[])?;
    let batch = trainer::data::build_batch(set, &mixture, &cfg.model, &cfg.train, variant.conditioning, 1);
    let bt = BatchTensors::new(&batch, &cfg.model, variant.conditioning, set.action_space.dims.len(), &device);
    let losses = forward_losses(&trainee, &bt, &cfg.model, &cfg.train);
    let grads = burn::optim::GradientsParams::from_grads(losses.total.backward(), &trainee);
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        std::hint::black_box(grad_norm(&trainee, &grads));
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(median(times))
}
