//! `g2a train`: trains a policy variant locally on datasets written by `g2a datagen`, with a
//! progress bar; the same training as a cluster's `train` task.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use clap::Args;
use trainer::{MixtureComponent, Observer, StepReport, TrainRun, TrainerConfig};

use super::sim::SuiteArg;

/// `g2a train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    suite: SuiteArg,
    /// A built-in configuration (tiny, paper) or a TOML file of the same shape.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// A dataset folder of `g2a datagen` (or its manifest.json); repeat to train on several
    /// (robot demos and a teleop set, say).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Where checkpoints go.
    #[arg(long)]
    out: PathBuf,
    /// Policy variant: gen2act, gen2act-notrack, rt1, rt1-gc, vid2robot.
    #[arg(long, default_value = "gen2act")]
    variant: String,
    /// Co-training mixture as SOURCE=WEIGHT pairs (for example expert=1,teleop=0.5); default:
    /// every demo alike.
    #[arg(long, value_delimiter = ',')]
    mixture: Vec<String>,
    /// Override the configuration's step count.
    #[arg(long)]
    steps: Option<u64>,
    /// Continue from this checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Threads of the training (0: every core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

fn parse_mixture(items: &[String]) -> anyhow::Result<Vec<MixtureComponent>> {
    items
        .iter()
        .map(|s| {
            let (source, w) = s
                .split_once('=')
                .with_context(|| format!("mixture item `{s}` is not SOURCE=WEIGHT (for example teleop=0.5)"))?;
            let weight: f64 =
                w.parse().with_context(|| format!("mixture weight `{w}` of `{source}` is not a number"))?;
            Ok(MixtureComponent { source: source.into(), weight })
        })
        .collect()
}

fn dataset_dir(p: &Path) -> PathBuf {
    if p.is_file() { p.parent().map(Path::to_path_buf).unwrap_or_default() } else { p.to_path_buf() }
}

struct Bar {
    bar: indicatif::ProgressBar,
}

impl Observer for Bar {
    fn step(&mut self, r: &StepReport) -> bool {
        self.bar.set_position(r.step);
        self.bar.set_message(format!(
            "bc {:.3} track {:.3} grad norm {:.2} {:.1} samples/s",
            r.bc, r.track, r.grad_norm, r.samples_per_s
        ));
        true
    }
    fn checkpoint(&mut self, path: &Path, step: u64) -> Result<(), trainer::TrainError> {
        self.bar.println(format!("step {step}: checkpoint {}", path.display()));
        Ok(())
    }
}

/// Runs `g2a train`.
pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let suite = a.suite.load()?;
    let mut cfg = TrainerConfig::named_or_file(&a.config)?;
    if let Some(s) = a.steps {
        cfg.train.steps = s;
    }
    let mixture = parse_mixture(&a.mixture)?;
    let mut sets = Vec::new();
    for d in &a.data {
        let dir = dataset_dir(d);
        let set = training::load_folder(&suite, &dir, cfg.model.image)
            .map_err(|e| anyhow::anyhow!("dataset {}: {e}", dir.display()))?;
        sets.push(set);
    }
    let mut set = sets.remove(0);
    for s in sets {
        if s.action_space != set.action_space {
            anyhow::bail!("the datasets use different action spaces; record them with one suite");
        }
        set.identity = format!("{}+{}", set.identity, s.identity);
        set.demos.extend(s.demos);
    }
    set.vocabulary = training::vocabulary(&suite, &set.demos);
    let bar = super::progress_bar(cfg.train.steps, &format!("train {}", a.variant), "steps");
    let mut obs = Bar { bar };
    let summary = trainer::train(
        &TrainRun {
            config: &cfg,
            variant: &a.variant,
            mixture: &mixture,
            set: &set,
            out_dir: &a.out,
            resume: a.resume.as_deref(),
            threads: a.threads,
        },
        &mut obs,
    )?;
    obs.bar.finish_and_clear();
    let last = summary.history.last().copied();
    if a.json {
        let v = serde_json::json!({
            "checkpoint": summary.checkpoint,
            "steps": summary.steps,
            "resumed_from": summary.resumed_from,
            "demos": set.demos.len(),
            "samples_per_s": summary.samples_per_s,
            "final_bc": last.map(|p| p.bc),
            "final_track": last.map(|p| p.track),
        });
        outln!("{}", serde_json::to_string_pretty(&v)?)?;
    } else {
        outln!(
            "trained {} ({}) on {} demos for {} steps at {:.1} samples/s: final bc {:.4}, track {:.4}\ncheckpoint {}",
            a.variant,
            cfg.name,
            set.demos.len(),
            summary.steps,
            summary.samples_per_s,
            last.map_or(f32::NAN, |p| p.bc),
            last.map_or(f32::NAN, |p| p.track),
            summary.checkpoint.display()
        )?;
    }
    Ok(())
}
