//! The `train` task kind, and the bridge from dataset artifacts to the trainer's demos.
//!
//! A `train` stage takes a `dataset` stage as input. It reads the dataset manifest, fetches
//! each pair and its robot episode by artifact id (lazily, in parallel), decodes them into
//! [`trainer::Demo`]s at the configuration's image size, and trains. It checkpoints through
//! the lease every `checkpoint_every` steps; an attempt that starts with a checkpoint (its
//! worker was lost) continues from it. Outputs: the final checkpoint `policy.g2ackpt` and
//! `train.json` (the loss curve and what was trained on).

use std::path::{Path, PathBuf};
use std::time::Instant;

use protocol::ArtifactId;
use protocol::stage::{Stage, TrainParams};
use rayon::prelude::*;
use serde::Serialize;
use sim_workers::datagen::{MANIFEST_VERSION, Manifest, PairRecord};
use sim_workers::pair::Pair;
use sim_workers::{Episode, Suite};
use telemetry::prometheus::{GaugeVec, Histogram, HistogramOpts, Opts};
use trainer::{Demo, Image, Observer, StepReport, TrackSet, TrainError, TrainRun, TrainSet, TrainerConfig};

use worker::{Context, ExecError, Executor, Output, TaskContext, WorkerMetrics};

/// Splits a `train` stage reads from its dataset unless it names others: the robot demos
/// of the seen tasks and the teleop set.
pub const DEFAULT_SPLITS: &[&str] = &["train", "teleop"];

fn tracks(q: &sim_workers::pair::QueryTracks, width: u32, height: u32) -> TrackSet {
    let (w, h) = (width.max(1) as f32, height.max(1) as f32);
    let t = &q.tracks;
    let query_frames =
        if q.queries.iter().all(|q| q.t == 0) { Vec::new() } else { q.queries.iter().map(|q| q.t as usize).collect() };
    TrackSet {
        frames: t.frames,
        points: t.points,
        xy: t.xy.iter().map(|p| [p[0] / w, p[1] / h]).collect(),
        visible: t.visible.clone(),
        query_frames,
    }
}

/// A simulator frame resized to the policy's `size x size`.
pub fn resize(f: &sim_workers::Frame, size: usize) -> Result<Image, TrainError> {
    Image::resized(f.width as usize, f.height as usize, &f.rgb, size)
}

/// One demo from a recorded episode and its pair, images at `size`.
pub fn demo_of(episode: &Episode, pair: &Pair, size: usize) -> Result<Demo, TrainError> {
    let frames = episode.frames.iter().map(|f| resize(f, size)).collect::<Result<Vec<_>, _>>()?;
    let video = pair.frames.iter().map(|f| resize(f, size)).collect::<Result<Vec<_>, _>>()?;
    let (vw, vh) = pair.frames.first().map_or((1, 1), |f| (f.width, f.height));
    Ok(Demo {
        source: episode.info.operator.clone(),
        instruction: episode.info.scene.instruction.clone(),
        frames,
        actions: episode.token_array(),
        gripper: episode.actions.iter().map(|a| a.gripper_closed).collect(),
        terminate: episode.actions.iter().map(|a| a.terminate).collect(),
        video,
        tau_g: tracks(&pair.tau_g, vw, vh),
        tau_r: tracks(&pair.tau_r, episode.info.width, episode.info.height),
    })
}

/// The words of the suite's instructions, colours and object types (and of the demos'
/// instructions): the language baseline's vocabulary.
pub fn vocabulary(suite: &Suite, demos: &[Demo]) -> Vec<String> {
    // An opt-in task's words come in with its demos: adding one to the suite leaves the
    // vocabulary (and so the training) of every pipeline that does not collect it as it was.
    let mut words: Vec<String> = suite
        .tasks
        .iter()
        .filter(|t| suite.drawn_by_default(&t.name))
        .flat_map(|t| trainer::data::words(&t.instruction.replace("{object}", " ")).collect::<Vec<_>>())
        .chain(
            suite.colors.keys().chain(suite.objects.keys()).flat_map(|w| trainer::data::words(w).collect::<Vec<_>>()),
        )
        .chain(demos.iter().flat_map(|d| trainer::data::words(&d.instruction).collect::<Vec<_>>()))
        .collect();
    words.sort();
    words.dedup();
    words
}

/// Where a manifest line's episode and pair files are (a local dataset folder, or the
/// artifacts fetched into the worker's cache).
pub type PairFiles<'a> = dyn Fn(&PairRecord) -> Result<(PathBuf, PathBuf), ExecError> + Sync + 'a;

/// Decodes the manifest's pairs of `splits` into a training set; `files` gives the episode
/// and pair file of a record.
pub fn load_set(
    suite: &Suite,
    manifest: &Manifest,
    splits: &[String],
    size: usize,
    identity: String,
    files: &PairFiles<'_>,
) -> Result<TrainSet, ExecError> {
    if manifest.version != MANIFEST_VERSION {
        return Err(ExecError::BadInput(format!(
            "dataset manifest version {} is not {MANIFEST_VERSION}",
            manifest.version
        )));
    }
    let records: Vec<&PairRecord> = manifest.pairs.iter().filter(|p| splits.contains(&p.split)).collect();
    if records.is_empty() {
        let mut have: Vec<&str> = manifest.pairs.iter().map(|p| p.split.as_str()).collect();
        have.sort_unstable();
        have.dedup();
        return Err(ExecError::BadInput(format!(
            "the dataset has no pairs of splits {}; it has {}",
            splits.join(", "),
            if have.is_empty() { "none".to_string() } else { have.join(", ") }
        )));
    }
    let loaded: Vec<(Demo, protocol::ActionSpace)> = records
        .par_iter()
        .map(|rec| {
            let (ep, pr) = files(rec)?;
            let of = |what: &str| format!("{what} of {} seed {}", rec.task, rec.seed);
            let episode = Episode::read(&ep).context(of("episode"))?;
            let pair = Pair::read(&pr).context(of("pair"))?;
            let demo = demo_of(&episode, &pair, size).context(of("demo"))?;
            Ok((demo, episode.info.action_space.clone()))
        })
        .collect::<Result<_, ExecError>>()?;
    let space = loaded[0].1.clone();
    if loaded.iter().any(|(_, s)| *s != space) {
        return Err(ExecError::BadInput(
            "the dataset's episodes use different action spaces; record them with one suite".into(),
        ));
    }
    let demos: Vec<Demo> = loaded.into_iter().map(|(d, _)| d).collect();
    let vocabulary = vocabulary(suite, &demos);
    Ok(TrainSet { demos, action_space: space, vocabulary, identity })
}

/// A `g2a datagen` folder's pairs, of every split it holds, decoded into a training set at
/// `size` pixels; the folder names the set.
pub fn load_folder(suite: &Suite, dir: &Path, size: usize) -> Result<TrainSet, ExecError> {
    // The manifest's error names its file.
    let manifest = Manifest::read(dir).map_err(|e| ExecError::BadInput(e.to_string()))?;
    let mut splits: Vec<String> = manifest.pairs.iter().map(|p| p.split.clone()).collect();
    splits.sort();
    splits.dedup();
    let files = |rec: &PairRecord| -> Result<(PathBuf, PathBuf), ExecError> {
        Ok((dir.join("episodes").join(&rec.episode), dir.join("pairs").join(&rec.pair)))
    };
    load_set(suite, &manifest, &splits, size, dir.display().to_string(), &files)
}

/// The training settings of a stage named `stage`: a named configuration (or a file), with
/// any setting overridden by `set = ["model.patch=8", ...]` (`section.field=value`, as `g2a
/// bench follow --set`; the configuration's name then records them, `tiny+model.patch=8`),
/// then by the stage's named overrides ([`TrainParams`]). `g2a submit` checks a pipeline's
/// train stages with it, so a value out of range is refused before anything runs.
pub fn stage_config(stage: &str, p: &TrainParams) -> Result<TrainerConfig, TrainError> {
    let bad = |message: String| TrainError::Config { origin: format!("stage `{stage}`"), message };
    let mut cfg = TrainerConfig::named_or_file(&p.config).map_err(|e| bad(format!("`config`: {e}")))?;
    for setting in &p.set {
        cfg = cfg.with_setting(setting).map_err(|e| bad(format!("`set`: {e}")))?;
    }
    if !p.set.is_empty() {
        cfg.name = format!("{}+{}", cfg.name, p.set.join("+"));
    }
    let t = &mut cfg.train;
    let whole = [
        (p.steps, &mut t.steps),
        (p.checkpoint_every, &mut t.checkpoint_every),
        (p.seed, &mut t.seed),
        (p.warmup, &mut t.warmup),
    ];
    for (v, to) in whole {
        if let Some(v) = v {
            *to = v;
        }
    }
    for (v, to) in [(p.batch, &mut t.batch), (p.augment_shift, &mut t.augment_shift)] {
        if let Some(v) = v {
            *to = v as usize;
        }
    }
    let reals = [
        (p.lr, &mut t.lr),
        (p.weight_decay, &mut t.weight_decay),
        (p.clip_norm, &mut t.clip_norm),
        (p.label_sigma, &mut t.label_sigma),
        (p.track_weight, &mut t.track_weight),
        (p.brightness, &mut t.brightness),
        (p.contrast, &mut t.contrast),
        (p.saturation, &mut t.saturation),
        (p.color, &mut t.color),
    ];
    for (v, to) in reals {
        if let Some(v) = v {
            *to = v;
        }
    }
    if let Some(scope) = p.clip_scope {
        t.clip_scope = scope;
    }
    cfg.validate().map_err(bad)?;
    Ok(cfg)
}

/// The splits a stage trains on: its `splits`, else [`DEFAULT_SPLITS`].
pub fn stage_splits(p: &TrainParams) -> Vec<String> {
    p.splits.clone().unwrap_or_else(|| DEFAULT_SPLITS.iter().map(|s| s.to_string()).collect())
}

/// The trainer's metrics in the worker's registry, labelled by task.
#[derive(Clone)]
pub struct TrainMetrics {
    step: GaugeVec,
    loss: GaugeVec,
    grad_norm: GaugeVec,
    samples: GaugeVec,
    checkpoint_seconds: Histogram,
}

impl TrainMetrics {
    /// Registers them.
    pub fn new(m: &WorkerMetrics) -> Self {
        let r = &m.registry;
        TrainMetrics {
            step: telemetry::register(
                r,
                GaugeVec::new(Opts::new("g2a_train_step", "Optimizer steps done by a training task"), &["task"]),
            ),
            loss: telemetry::register(
                r,
                GaugeVec::new(
                    Opts::new("g2a_train_loss", "Latest training loss of a task, by kind (bc, track)"),
                    &["task", "kind"],
                ),
            ),
            grad_norm: telemetry::register(
                r,
                GaugeVec::new(
                    Opts::new(
                        "g2a_train_grad_norm",
                        "L2 norm of all gradients of a task's latest step together, before clipping",
                    ),
                    &["task"],
                ),
            ),
            samples: telemetry::register(
                r,
                GaugeVec::new(Opts::new("g2a_train_samples_per_second", "Training samples per second"), &["task"]),
            ),
            checkpoint_seconds: telemetry::register(
                r,
                Histogram::with_opts(
                    HistogramOpts::new("g2a_train_checkpoint_seconds", "Seconds to write and upload a checkpoint")
                        .buckets(telemetry::TASK_SECONDS_BUCKETS.to_vec()),
                ),
            ),
        }
    }
}

#[derive(Serialize)]
struct TrainRecord<'a> {
    format: &'static str,
    config: &'a TrainerConfig,
    variant: &'a str,
    mixture: &'a [trainer::MixtureComponent],
    dataset: &'a str,
    demos: usize,
    splits: &'a [String],
    history: &'a [trainer::LossPoint],
}

struct TaskObserver<'a> {
    ctx: &'a TaskContext<'a>,
    metrics: &'a TrainMetrics,
    task: String,
    last_progress: Instant,
}

impl Observer for TaskObserver<'_> {
    fn step(&mut self, r: &StepReport) -> bool {
        self.metrics.step.with_label_values(&[&self.task]).set(r.step as f64);
        self.metrics.loss.with_label_values(&[&self.task, "bc"]).set(f64::from(r.bc));
        self.metrics.loss.with_label_values(&[&self.task, "track"]).set(f64::from(r.track));
        self.metrics.grad_norm.with_label_values(&[&self.task]).set(f64::from(r.grad_norm));
        self.metrics.samples.with_label_values(&[&self.task]).set(r.samples_per_s);
        if self.last_progress.elapsed().as_millis() >= 500 || r.step == r.steps {
            self.last_progress = Instant::now();
            self.ctx.progress(
                r.step as f64 / r.steps as f64,
                &format!(
                    "step {}/{} bc {:.4} track {:.4} lr {:.2e} grad norm {:.3} {:.1} samples/s",
                    r.step, r.steps, r.bc, r.track, r.lr, r.grad_norm, r.samples_per_s
                ),
            );
        }
        true
    }

    fn checkpoint(&mut self, path: &Path, step: u64) -> Result<(), TrainError> {
        let began = Instant::now();
        let r = self.ctx.checkpoint(path);
        self.metrics.checkpoint_seconds.observe(began.elapsed().as_secs_f64());
        r.map_err(|e| TrainError::Observer { step, kind: e.kind(), message: e.to_string() })
    }
}

/// `train`: trains one policy variant on a dataset stage's pairs.
pub struct Train {
    suite: Suite,
    metrics: TrainMetrics,
    threads: usize,
}

impl Train {
    /// With the task suite, each task training on `threads` threads (0: every core).
    pub fn new(suite: Suite, metrics: TrainMetrics, threads: usize) -> Self {
        Train { suite, metrics, threads }
    }
}

impl Executor for Train {
    fn kind(&self) -> &str {
        "train"
    }

    fn run(&self, ctx: &TaskContext) -> Result<Vec<Output>, ExecError> {
        let Stage::Train(p) = &ctx.stage else { return Err(ctx.not_mine("train")) };
        let cfg = stage_config(&ctx.lease.stage.name, p)?;
        let variant = p.variant.clone();
        trainer::Variant::named(&variant)?;
        let mixture = p.mixture.clone();
        let splits = stage_splits(p);
        let group = ctx.lease.input_groups.iter().find(|g| g.kind == "dataset").ok_or_else(|| {
            ExecError::BadInput(format!("stage `{}` needs a `dataset` stage among its inputs", ctx.lease.stage.name))
        })?;
        let manifest_id = group.outputs.last().ok_or_else(|| {
            ExecError::BadInput(format!("dataset task {}/{} produced nothing", group.stage, group.shard))
        })?;
        let manifest_path = ctx.fetch(manifest_id)?;
        let manifest: Manifest = serde_json::from_slice(
            &std::fs::read(&manifest_path).map_err(|e| ExecError::storage("reading", &manifest_path, e))?,
        )
        .map_err(|e| {
            ExecError::BadInput(format!("the output of {}/{} is not a dataset manifest: {e}", group.stage, group.shard))
        })?;
        ctx.progress(0.0, &format!("fetching and decoding {} pairs", manifest.pairs.len()));
        let id = |s: &str, what: &str| -> Result<ArtifactId, ExecError> {
            ArtifactId::try_from(s.to_string()).map_err(|e| ExecError::BadInput(format!("the manifest's {what}: {e}")))
        };
        let files = |rec: &PairRecord| -> Result<(PathBuf, PathBuf), ExecError> {
            Ok((ctx.fetch(&id(&rec.episode, "episode")?)?, ctx.fetch(&id(&rec.pair, "pair")?)?))
        };
        let set = load_set(&self.suite, &manifest, &splits, cfg.model.image, manifest_id.to_string(), &files)?;
        if let Some(r) = &ctx.resume {
            let step = trainer::Checkpoint::read(r, false).map(|c| c.meta.step).unwrap_or(0);
            ctx.progress(0.0, &format!("resuming from the checkpoint of step {step}"));
        }
        let out_dir = ctx.workdir.join("checkpoints");
        let run = TrainRun {
            config: &cfg,
            variant: &variant,
            mixture: &mixture,
            set: &set,
            out_dir: &out_dir,
            resume: ctx.resume.as_deref(),
            threads: self.threads,
        };
        let mut obs = TaskObserver {
            ctx,
            metrics: &self.metrics,
            task: ctx.lease.task.to_string(),
            last_progress: Instant::now(),
        };
        let summary = trainer::train(&run, &mut obs)?;
        let policy = ctx.workdir.join("policy.g2ackpt");
        std::fs::copy(&summary.checkpoint, &policy)
            .map_err(|e| ExecError::storage("copying", &summary.checkpoint, e))?;
        let record = TrainRecord {
            format: "gen2act.train",
            config: &cfg,
            variant: &variant,
            mixture: &mixture,
            dataset: &set.identity,
            demos: set.demos.len(),
            splits: &splits,
            history: &summary.history,
        };
        Ok(vec![Output::File(policy), ctx.output_json("train.json", &record)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trainer::config::ClipScope;

    /// The configuration of a train stage, `policy`, with the parameter lines `params`.
    fn one_train_stage(params: &str) -> Result<TrainerConfig, String> {
        let text =
            format!("name = \"p\"\n[[stages]]\nname = \"policy\"\nkind = \"train\"\n[stages.params]\n{params}\n");
        let spec = protocol::PipelineSpec::parse(&text, "test.toml").map_err(|e| e.to_string())?;
        let Ok(Stage::Train(p)) = spec.stages[0].parsed() else { panic!("a train stage") };
        stage_config("policy", &p).map_err(|e| e.to_string())
    }

    #[test]
    fn an_opt_in_task_leaves_the_vocabulary_of_data_without_it_as_it_was() {
        let suite = Suite::builtin().expect("suite");
        // The built-in suite without its opt-in tasks: their tables and `opt_in` lines gone.
        let opt_in = &suite.train.opt_in;
        let line = format!("opt_in = [{}]\n", opt_in.iter().map(|t| format!("\"{t}\"")).collect::<Vec<_>>().join(", "));
        assert!(sim_workers::suite::BUILTIN_SUITE.contains(&line), "{line}");
        let mut without = sim_workers::suite::BUILTIN_SUITE.replace(&line, "");
        for task in opt_in {
            let start = without.find(&format!("name = \"{task}\"")).expect("the trace task");
            let block = without[..start].rfind("[[tasks]]").expect("its table");
            let end = start + without[start..].find("\n\n").expect("its end");
            without.replace_range(block..end, "");
        }
        let before = Suite::parse(&without, "without the trace tasks").expect("suite without them");
        assert!(opt_in.len() >= 5 && opt_in.iter().all(|t| before.task(t).is_none()), "{opt_in:?}");
        let v = vocabulary(&suite, &[]);
        assert_eq!(v, vocabulary(&before, &[]));
        assert!(v.contains(&"cabinet".to_string()) && !v.contains(&"trace".to_string()), "{v:?}");
    }

    #[test]
    fn stage_parameters_override_the_named_configuration() {
        let cfg = one_train_stage(
            "steps = 7\nbatch = 3\nseed = 4\naugment_shift = 2\nlr = 1\ncontrast = 0.25\ncolor = 0.1\nclip_norm = 0\n\
             clip_scope = \"global\"\nwarmup = 5\nweight_decay = 0.01",
        )
        .expect("config");
        let tiny = TrainerConfig::named_or_file("tiny").expect("tiny");
        let t = &cfg.train;
        assert_eq!((t.steps, t.batch, t.seed, t.augment_shift), (7, 3, 4, 2));
        assert_eq!((t.lr, t.contrast, t.color), (1.0, 0.25, 0.1), "an integer is taken for a number");
        assert_eq!((t.clip_norm, t.clip_scope, t.warmup, t.weight_decay), (0.0, ClipScope::Global, 5, 0.01));
        // What the stage does not set is the configuration's.
        assert_eq!(
            (t.saturation, t.brightness, t.checkpoint_every),
            (0.0, tiny.train.brightness, tiny.train.checkpoint_every)
        );
        assert_eq!(cfg.model, tiny.model);
        // Any other setting by `set`, recorded in the configuration's name; a named
        // parameter applies after it.
        let cfg = one_train_stage("set = [\"model.patch=8\", \"train.lr=0.5\"]\nlr = 0.25").expect("config");
        assert_eq!((cfg.model.patch, cfg.train.lr), (8, 0.25));
        assert_eq!(cfg.name, "tiny+model.patch=8+train.lr=0.5");
        let e = one_train_stage("set = [\"model.patch=7\"]").expect_err("a patch that does not divide the image");
        assert!(e.contains("stage `policy`: `set`: ") && e.contains("model.patch=7"), "{e}");
        let e = one_train_stage("clip_scope = \"layer\"").expect_err("an unknown scope");
        assert!(e.contains("`policy`") && e.contains("`global`"), "{e}");
    }
}
