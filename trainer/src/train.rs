//! Behaviour cloning with the track-prediction auxiliary loss, co-trained over a mixture.
//!
//! AdamW with linear warmup and cosine decay, per-tensor gradient clipping, seeded
//! initialisation; batches are built by a producer thread (rayon inside) `prefetch` steps
//! ahead of the optimizer. A checkpoint every `checkpoint_every` steps and at the end holds
//! the optimizer state, so a resumed run continues with the same batches, learning rates and
//! moments as an uninterrupted one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::channel;
use std::time::{Duration, Instant};

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer, grad_clipping::GradientClippingConfig};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor};

use crate::checkpoint::{CHECKPOINT_VERSION, Checkpoint, CheckpointMeta, LossPoint};
use crate::config::{ClipScope, Conditioning, MixtureComponent, ModelConfig, TrainConfig, TrainerConfig, Variant};
use crate::data::{Batch, Mixture, TrainSet, build_batch, check};
use crate::error::TrainError;
use crate::model::{PolicyNet, TrackHeads, Trainee};

mod loss;
pub use loss::{
    BatchTensors, Losses, bc_loss, forward_losses, gaussian_targets, masked_cross_entropy, masked_soft_cross_entropy,
    masked_track_loss,
};

/// The backends of this build, by the names `G2A_DEVICE` takes.
pub fn backends() -> Vec<&'static str> {
    let mut have = vec!["flex"];
    if cfg!(feature = "ndarray") {
        have.push("ndarray");
    }
    if cfg!(feature = "tch") {
        have.extend(["libtorch", "libtorch-cuda"]);
    }
    if cfg!(feature = "cuda") {
        have.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        have.push("wgpu");
    }
    have
}

/// The backend named by `G2A_DEVICE`: `flex` (burn's CPU backend, the default), `ndarray`
/// (burn's ndarray backend, with OpenBLAS under the trainer's `openblas` feature), or `cuda`
/// / `wgpu`, each in a build with the trainer's feature of that name.
pub fn backend() -> Result<Device, TrainError> {
    let name = std::env::var("G2A_DEVICE").unwrap_or_else(|_| "flex".into());
    match name.as_str() {
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "ndarray")]
        // burn 0.22 deprecates its ndarray backend in favour of flex; kept to compare them.
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "tch")]
        // burn 0.22 deprecates its LibTorch backend; kept to compare it (docs/training_speed.md).
        #[allow(deprecated)]
        "libtorch" => {
            // LibTorch's operations would each spread over its own OpenMP threads, on top of
            // the training's parts on its rayon pool (one a thread): one thread each keeps the
            // count of busy threads the pool's, as with flex. A run whose batch is one part
            // (`paper` at batch 1) can give them the cores with G2A_LIBTORCH_THREADS.
            let threads = match std::env::var("G2A_LIBTORCH_THREADS") {
                Err(_) => 1,
                Ok(v) => v.parse::<i32>().ok().filter(|&n| n >= 1).ok_or_else(|| TrainError::Host {
                    origin: "G2A_LIBTORCH_THREADS".into(),
                    message: format!("`{v}` is not a thread count; give a whole number of at least 1"),
                })?,
            };
            tch::set_num_threads(threads);
            Ok(Device::libtorch())
        }
        #[cfg(feature = "tch")]
        #[allow(deprecated)]
        "libtorch-cuda" => Ok(Device::libtorch_cuda(0)),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => Err(TrainError::Host {
            origin: "G2A_DEVICE".into(),
            message: format!(
                "`{other}` is not a backend of this build; use one of {} (the others need the trainer's feature of their name: ndarray or openblas, tch for libtorch, cuda, wgpu)",
                backends().join(", ")
            ),
        }),
    }
}

/// The training device: [`backend`] with autodiff.
pub fn train_device() -> Result<Device, TrainError> {
    Ok(backend()?.autodiff())
}

/// The inference device: [`backend`] without autodiff.
pub fn inference_device() -> Result<Device, TrainError> {
    backend()
}

/// What to train.
#[derive(Debug, Clone)]
pub struct TrainRun<'a> {
    /// Sizes and settings.
    pub config: &'a TrainerConfig,
    /// The variant's name (see [`crate::config::VARIANTS`]).
    pub variant: &'a str,
    /// The co-training mixture (empty: every demo alike).
    pub mixture: &'a [MixtureComponent],
    /// The data.
    pub set: &'a TrainSet,
    /// Where checkpoints go.
    pub out_dir: &'a Path,
    /// A checkpoint to continue from.
    pub resume: Option<&'a Path>,
    /// Threads of the run's own pool, which the backend's tensor operations and the batch
    /// builder share (0: every core of the host). Two runs side by side on one host each get
    /// their share of its cores; see [`threads_for`]. Each step's batch is computed in as many
    /// parts of whole episodes as there are threads (at most one an episode), each part's
    /// passes on a thread ([`step_gradients`]): the same gradient whatever the count, up to
    /// rounding, and the same bits for the same count, so a run resumes exactly on as many
    /// threads as it began with.
    pub threads: usize,
}

/// The threads a run gets when `slots` runs share the host: the cores divided among them, at
/// least one each.
pub fn threads_for(slots: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    (cores / slots.max(1)).max(1)
}

/// One optimizer step, as reported to the observer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Steps done.
    pub step: u64,
    /// Steps planned.
    pub steps: u64,
    /// Behaviour-cloning loss of the step.
    pub bc: f32,
    /// Track loss of the step (0 without it).
    pub track: f32,
    /// Learning rate.
    pub lr: f64,
    /// The L2 norm of all the step's gradients together, before any clipping.
    pub grad_norm: f32,
    /// Samples per second over the run so far.
    pub samples_per_s: f64,
}

/// Receives progress; returning `false` from `step` stops the run. `Send`, since the run's
/// loop runs on a thread of its own pool.
pub trait Observer: Send {
    /// After every step.
    fn step(&mut self, report: &StepReport) -> bool;
    /// After a checkpoint is written (upload it, record it); an error (a
    /// [`TrainError::Observer`]) stops the run.
    fn checkpoint(&mut self, path: &Path, step: u64) -> Result<(), TrainError>;
}

/// An observer that does nothing.
pub struct Quiet;

impl Observer for Quiet {
    fn step(&mut self, _: &StepReport) -> bool {
        true
    }
    fn checkpoint(&mut self, _: &Path, _: u64) -> Result<(), TrainError> {
        Ok(())
    }
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// The final checkpoint.
    pub checkpoint: PathBuf,
    /// Every checkpoint written by this run, in order.
    pub checkpoints: Vec<PathBuf>,
    /// Steps done (the configured total).
    pub steps: u64,
    /// The step this run started from (0, or the resumed checkpoint's).
    pub resumed_from: u64,
    /// Mean samples per second of this run.
    pub samples_per_s: f64,
    /// Share of the run the optimizer spent waiting for a batch (0: the data was always ready).
    pub data_wait_share: f64,
    /// The loss curve, resumed part included.
    pub history: Vec<LossPoint>,
}

/// The learning rate of step `step` (1-based): linear warmup, then cosine decay to zero.
pub fn learning_rate(cfg: &TrainerConfig, step: u64) -> f64 {
    let t = &cfg.train;
    if step <= t.warmup {
        return t.lr * step as f64 / t.warmup.max(1) as f64;
    }
    let span = t.steps.saturating_sub(t.warmup).max(1) as f64;
    let progress = ((step - t.warmup) as f64 / span).min(1.0);
    t.lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// What one batch gives the optimizer: its losses and the gradients of their total.
pub struct StepGradients {
    /// The behaviour-cloning loss.
    pub bc: f32,
    /// The track loss (0 without track heads).
    pub track: f32,
    /// The gradients of `bc + track_weight * track`.
    pub grads: GradientsParams,
}

/// The losses and gradients of `batch`, computed in `parts` parts of whole episodes at once on
/// the current rayon pool (each part's forward and backward pass on a thread of its own), their
/// gradients added in order. The sum is the whole batch's gradient: each part's losses are
/// scaled by its share of the batch's loss weights ([`BatchTensors::part`]). One part is the
/// whole batch in one pass.
#[allow(clippy::too_many_arguments)]
pub fn step_gradients(
    trainee: &Trainee,
    batch: Batch,
    parts: usize,
    m: &ModelConfig,
    train: &TrainConfig,
    conditioning: Conditioning,
    dims: usize,
    device: &Device,
) -> StepGradients {
    use rayon::prelude::*;
    let one = |trainee: &Trainee, bt: BatchTensors| {
        let losses = forward_losses(trainee, &bt, m, train);
        let bc: f32 = losses.bc.clone().into_scalar();
        let track: f32 = losses.track.as_ref().map_or(0.0, |x| x.clone().into_scalar());
        StepGradients { bc, track, grads: GradientsParams::from_grads(losses.total.backward(), trainee) }
    };
    let episodes = batch.episode_count();
    let parts = parts.clamp(1, episodes.max(1));
    if parts == 1 {
        return one(trainee, BatchTensors::from_batch(batch, m, conditioning, dims, device));
    }
    let whole = batch.loss_weights();
    let done: Vec<StepGradients> = (0..parts)
        .into_par_iter()
        .map(|p| {
            let part = batch.episodes(p * episodes / parts..(p + 1) * episodes / parts);
            one(&own_leaves(trainee), BatchTensors::part(part, whole, m, conditioning, dims, device))
        })
        .collect();
    let mut sum = burn::optim::GradientsAccumulator::<Trainee>::new();
    let (mut bc, mut track) = (0.0, 0.0);
    for d in done {
        bc += d.bc;
        track += d.track;
        sum.accumulate(trainee, d.grads);
    }
    StepGradients { bc, track, grads: sum.grads() }
}

/// The trainee with the same parameters (values and ids) as leaves of its own. burn's autodiff
/// joins every pass that reads one leaf into one graph behind one lock, so two parts' passes
/// over the shared leaves would run one after the other, and a backward pass holding that
/// graph's lock while another pass registers an operation can deadlock (seen in burn 0.22.1).
fn own_leaves(trainee: &Trainee) -> Trainee {
    struct Leaves;
    impl burn::module::ModuleMapper for Leaves {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| t.detach().require_grad())
        }
    }
    trainee.clone().map(&mut Leaves)
}

/// A freshly initialised trainee for a run, seeded.
pub fn init_trainee(config: &TrainerConfig, variant: Variant, set: &TrainSet, device: &Device) -> Trainee {
    device.seed(config.train.seed);
    let m = &config.model;
    let net = PolicyNet::new(
        m,
        variant.conditioning,
        set.action_space.dims.len(),
        set.action_space.bins as usize,
        set.vocabulary.len(),
        device,
    );
    let tracks =
        (variant.track_loss && variant.conditioning == Conditioning::Video).then(|| TrackHeads::new(m, device));
    Trainee { net, tracks }
}

fn record_bytes<M: Module>(m: &M, path: &Path) -> Result<Vec<u8>, TrainError> {
    let bytes = m
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| TrainError::Checkpoint { path: path.into(), message: format!("encoding weights: {e:?}") })?;
    Ok(bytes.to_vec())
}

pub(crate) fn load_module<M: Module>(m: M, bytes: &[u8], path: &Path, what: &str) -> Result<M, TrainError> {
    let bad = |e: String| TrainError::Checkpoint { path: path.into(), message: format!("its {what} do not load: {e}") };
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec())).map_err(|e| bad(format!("{e:?}")))?;
    m.try_load_record(record).map_err(|e| bad(format!("{e:?}")))
}

/// AdamW, clipping each tensor's gradient when the configuration says so (a global clip is
/// applied before the step, by `clip_global`).
fn optimizer(config: &TrainerConfig) -> ModuleOptimizer {
    let t = &config.train;
    let per_tensor = t.clipping() == Some(ClipScope::Tensor);
    AdamWConfig::new()
        .with_weight_decay(t.weight_decay as f32)
        .with_grad_clipping(per_tensor.then_some(GradientClippingConfig::Norm(t.clip_norm as f32)))
        .init()
}

/// The sum of squares of a module's gradients, added up in the module's own order (so the
/// same gradients give the same bits) as one tensor, read once.
struct GradSquares<'a> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for GradSquares<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let squares = (g.clone() * g).sum();
            self.sum = Some(match self.sum.take() {
                Some(sum) => sum + squares,
                None => squares,
            });
        }
    }
}

/// The L2 norm of all of `module`'s gradients together.
pub fn grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    let mut squares = GradSquares { grads, sum: None };
    module.visit(&mut squares);
    squares.sum.map_or(0.0, |s| f64::from(s.into_scalar::<f32>()).sqrt())
}

/// Multiplies each of a module's gradients by one factor.
struct GradScale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for GradScale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// Scales every gradient of `module` by one factor so that their norm taken together, `norm`
/// (from [`grad_norm`]), is at most `max_norm` (PyTorch's `clip_grad_norm_`).
pub(crate) fn clip_global<M: Module>(
    module: &M,
    mut grads: GradientsParams,
    norm: f64,
    max_norm: f64,
) -> GradientsParams {
    if norm > max_norm {
        let mut scale = GradScale { grads: &mut grads, factor: (max_norm / norm) as f32 };
        module.visit(&mut scale);
    }
    grads
}

/// A pool of `threads` threads (0: one per core), named `g2a-{name}-N`: a training's, a
/// policy's or a benchmark's own.
pub fn thread_pool(threads: usize, name: &'static str) -> Result<rayon::ThreadPool, TrainError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("g2a-{name}-{i}"))
        .build()
        .map_err(|e| TrainError::Host {
            origin: "threads".into(),
            message: format!("a pool of {threads} {name} threads cannot be started: {e}"),
        })
}

/// Runs `body` with a source of the batches of steps `first..=last`, built up to `prefetch`
/// steps ahead as jobs of the current rayon pool. A thread that waits for a batch runs the
/// pool's pending jobs itself, so a pool of one thread builds its own batches instead of
/// deadlocking, and a core that the optimizer's serial work leaves idle builds the next one.
fn with_batches<R: Send>(
    first: u64,
    last: u64,
    prefetch: usize,
    build: &(dyn Fn(u64) -> Batch + Sync),
    body: impl FnOnce(&mut dyn FnMut() -> Option<(u64, Batch)>) -> R + Send,
) -> R {
    rayon::scope(|s| {
        let (tx, rx) = channel::<(u64, Batch)>();
        let spawn = |step: u64| {
            let tx = tx.clone();
            // The receiver outlives every job: the scope ends after them.
            s.spawn(move |_| drop(tx.send((step, build(step)))));
        };
        let mut spawned = first;
        while spawned <= last && spawned < first + prefetch.max(1) as u64 {
            spawn(spawned);
            spawned += 1;
        }
        let (mut ready, mut want) = (BTreeMap::new(), first);
        let mut next = || {
            if want > last {
                return None;
            }
            let batch = loop {
                if let Some(b) = ready.remove(&want) {
                    break b;
                }
                match rx.try_recv() {
                    Ok((step, b)) => drop(ready.insert(step, b)),
                    Err(_) if rayon::yield_now() == Some(rayon::Yield::Executed) => {}
                    Err(_) => {
                        if let Ok((step, b)) = rx.recv_timeout(Duration::from_micros(200)) {
                            ready.insert(step, b);
                        }
                    }
                }
            };
            if spawned <= last {
                spawn(spawned);
                spawned += 1;
            }
            want += 1;
            Some((want - 1, batch))
        };
        body(&mut next)
    })
}

/// Refuses a run that cannot succeed before anything is allocated: its configuration, its
/// variant, the host's memory, its data and mixture; makes its checkpoint folder.
fn prepare(run: &TrainRun<'_>) -> Result<(Variant, Mixture), TrainError> {
    let cfg = run.config;
    cfg.validate().map_err(|message| TrainError::Config { origin: cfg.name.clone(), message })?;
    let variant = Variant::named(run.variant)?;
    if let Some(available) = crate::memory::available_bytes() {
        crate::memory::check_fits(cfg, variant, available)?;
    }
    run.set.action_space.validate().map_err(|e| TrainError::Data(format!("the action space: {e}")))?;
    check(run.set, &cfg.model)?;
    let mixture = Mixture::new(&run.set.demos, run.mixture)?;
    std::fs::create_dir_all(run.out_dir).map_err(|cause| TrainError::Io {
        what: "creating the checkpoint folder".into(),
        path: run.out_dir.into(),
        cause,
    })?;
    Ok((variant, mixture))
}

/// Where the run starts: fresh weights at step 0, or (resuming) the checkpoint's weights,
/// optimizer state, step and loss history.
fn start_state(
    run: &TrainRun<'_>,
    variant: Variant,
    device: &Device,
) -> Result<(Trainee, ModuleOptimizer, u64, Vec<LossPoint>), TrainError> {
    let cfg = run.config;
    let mut trainee = init_trainee(cfg, variant, run.set, device);
    let optim = optimizer(cfg);
    let Some(path) = run.resume else { return Ok((trainee, optim, 0, Vec::new())) };
    let ck = Checkpoint::read(path, true)?;
    ck.check_resumable(path, cfg, run.variant)?;
    trainee.net = load_module(trainee.net, &ck.policy, path, "policy weights")?;
    if let Some(tr) = trainee.tracks.take() {
        trainee.tracks = Some(load_module(tr, &ck.tracks, path, "track-head weights")?);
    }
    let optim = optim
        .from_bytes(Bytes::from_bytes_vec(ck.optimizer.clone()))
        .map_err(|e| TrainError::Checkpoint { path: path.into(), message: format!("its optimizer state: {e:?}") })?;
    Ok((trainee, optim, ck.meta.step, ck.meta.history))
}

/// A checkpoint of `trainee` and `optim` at `meta`'s step, written to `path`.
fn write_checkpoint(
    trainee: &Trainee,
    optim: &ModuleOptimizer,
    meta: CheckpointMeta,
    path: &Path,
) -> Result<(), TrainError> {
    let ck = Checkpoint {
        meta,
        policy: record_bytes(&trainee.net, path)?,
        tracks: match &trainee.tracks {
            Some(tr) => record_bytes(tr, path)?,
            None => Vec::new(),
        },
        optimizer: optim
            .into_bytes()
            .map_err(|e| TrainError::Checkpoint {
                path: path.into(),
                message: format!("encoding the optimizer state: {e:?}"),
            })?
            .to_vec(),
    };
    ck.write(path)
}

/// Trains a policy. Progress and checkpoints go to `observer`.
pub fn train(run: &TrainRun<'_>, observer: &mut dyn Observer) -> Result<TrainSummary, TrainError> {
    let cfg = run.config;
    let (variant, mixture) = prepare(run)?;
    let device = train_device()?;
    let (mut trainee, mut optim, start, mut history) = start_state(run, variant, &device)?;
    let steps = cfg.train.steps;
    let dims = run.set.action_space.dims.len();
    let conditioning = variant.conditioning;
    let mut checkpoints: Vec<PathBuf> = Vec::new();
    let began = Instant::now();
    let mut done_here = 0u64;
    let mut data_wait = 0.0f64;
    let mut last_checkpoint: Option<PathBuf> = run.resume.map(Path::to_path_buf);
    let meta_for = |step: u64, history: &[LossPoint]| CheckpointMeta {
        format_version: CHECKPOINT_VERSION,
        trainer_version: env!("CARGO_PKG_VERSION").into(),
        config: cfg.clone(),
        model_hash: cfg.model_hash(),
        variant_name: run.variant.into(),
        variant,
        mixture: run.mixture.to_vec(),
        step,
        steps,
        action_space: run.set.action_space.clone(),
        vocabulary: run.set.vocabulary.clone(),
        data: run.set.identity.clone(),
        history: history.to_vec(),
    };
    let (set, m, t) = (run.set, &cfg.model, &cfg.train);
    let build = |step: u64| build_batch(set, &mixture, m, t, conditioning, step);
    let pool = thread_pool(run.threads, "train")?;
    // A part of the batch a thread, each part whole episodes.
    let parts = pool.current_num_threads();
    let result: Result<(), TrainError> = pool.install(|| {
        with_batches(start + 1, steps, t.prefetch, &build, |next| {
            loop {
                let wait = Instant::now();
                let Some((step, batch)) = next() else { break };
                data_wait += wait.elapsed().as_secs_f64();
                let StepGradients { bc, track, mut grads } =
                    step_gradients(&trainee, batch, parts, m, t, conditioning, dims, &device);
                if !bc.is_finite() || !track.is_finite() {
                    return Err(TrainError::NotFinite { step, bc, track, last_checkpoint: last_checkpoint.clone() });
                }
                let norm = grad_norm(&trainee, &grads);
                if t.clipping() == Some(ClipScope::Global) {
                    grads = clip_global(&trainee, grads, norm, t.clip_norm);
                }
                let lr = learning_rate(cfg, step);
                trainee = optim.step(lr, trainee, grads);
                done_here += 1;
                history.push(LossPoint { step, bc, track, lr, grad_norm: Some(norm as f32) });
                let samples_per_s = (done_here as f64 * t.batch as f64) / began.elapsed().as_secs_f64().max(1e-9);
                if !observer.step(&StepReport { step, steps, bc, track, lr, grad_norm: norm as f32, samples_per_s }) {
                    return Err(TrainError::Stopped(step));
                }
                if step % t.checkpoint_every == 0 || step == steps {
                    let path = run.out_dir.join(format!("checkpoint-{step:08}.g2ackpt"));
                    write_checkpoint(&trainee, &optim, meta_for(step, &history), &path)?;
                    observer.checkpoint(&path, step)?;
                    last_checkpoint = Some(path.clone());
                    checkpoints.push(path);
                }
            }
            Ok(())
        })
    });
    result?;
    let elapsed = began.elapsed().as_secs_f64().max(1e-9);
    let checkpoint = last_checkpoint
        .ok_or_else(|| TrainError::Data(format!("nothing to train: the run is already at step {start} of {steps}")))?;
    Ok(TrainSummary {
        checkpoint,
        checkpoints,
        steps,
        resumed_from: start,
        samples_per_s: done_here as f64 * cfg.train.batch as f64 / elapsed,
        data_wait_share: data_wait / elapsed,
        history,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::TensorData;

    fn norms(m: &Linear, grads: &GradientsParams) -> (f64, Vec<f32>) {
        let weight: Vec<f32> =
            grads.get::<2>(m.weight.id).expect("weight grad").into_data().try_to_vec::<f32>().expect("f32");
        (grad_norm(m, grads), weight)
    }

    #[test]
    fn a_global_clip_bounds_the_norm_of_all_gradients_together_and_keeps_their_direction() {
        let device = train_device().expect("device");
        let m: Linear = LinearConfig::new(6, 3).init(&device);
        let x = Tensor::<2>::from_data(TensorData::new((0..12).map(|i| i as f32 - 4.0).collect(), [2, 6]), &device);
        let grads = || GradientsParams::from_grads(m.forward(x.clone()).mul_scalar(10.0).sum().backward(), &m);
        let (before, w) = norms(&m, &grads());
        assert!(before > 1.0, "the test needs a gradient above the bound: {before}");
        let bias: Vec<f32> = grads()
            .get::<1>(m.bias.as_ref().expect("bias").id)
            .expect("bias grad")
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let by_hand = w.iter().chain(&bias).map(|&g| f64::from(g) * f64::from(g)).sum::<f64>().sqrt();
        assert!((before - by_hand).abs() <= 1e-5 * by_hand, "the norm of weight and bias together: {before} {by_hand}");
        let (after, w_after) = norms(&m, &clip_global(&m, grads(), before, 1.0));
        assert!((after - 1.0).abs() < 1e-4, "clipped to the bound: {after}");
        let ratio = (1.0 / before) as f32;
        for (a, b) in w.iter().zip(&w_after) {
            assert!((a * ratio - b).abs() <= 1e-5 * a.abs().max(1.0), "one factor for every entry: {a} -> {b}");
        }
        // Below the bound nothing changes.
        assert_eq!(norms(&m, &clip_global(&m, grads(), before, before * 2.0)).1, w);
    }
}
