//! `g2a bench ...`: benchmarks that print figures.

use clap::{Args, Subcommand};
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};

/// Subcommands of `g2a bench`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Physics steps/s, rendered frames/s and expert episodes/s per core.
    Sim(SimBenchArgs),
    /// The expert's (or teleop operator's) success rate on every task over many seeds.
    Expert(ExpertBenchArgs),
    /// Generated human videos per second and tracked points per second.
    Datagen(SimBenchArgs),
    /// No-op task throughput, lease round trips, artifact transfer rates.
    Scheduler(SchedulerBenchArgs),
    /// Training samples/s, inference actions/s, GFLOP/s against the matmul rate.
    Train(TrainBenchArgs),
    /// Evaluation episodes per hour per core and where an eval task's time goes.
    Eval(super::bench_eval::EvalBenchArgs),
    /// How soon each policy variant learns to use what its frames show: loss curves on
    /// synthetic reaching demos whose target only the video shows at the first step (after
    /// it, the robot's own motion shows it too).
    Follow(FollowBenchArgs),
}

/// `g2a bench follow`.
#[derive(Debug, Args)]
pub struct FollowBenchArgs {
    /// Policy variants, comma-separated, each trained alike on the same demos.
    #[arg(long, value_delimiter = ',', default_value = "gen2act,gen2act-notrack,rt1-gc,rt1")]
    variants: Vec<String>,
    /// Training seeds, comma-separated: each variant is trained once with each (when a run
    /// leaves the loss's first plateau depends on its seed).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    seeds: Vec<u64>,
    /// Training steps per run (at least 80).
    #[arg(long, default_value_t = 6000)]
    steps: u64,
    /// Synthetic demos.
    #[arg(long, default_value_t = 256)]
    demos: usize,
    /// Where the demos' targets lie: `corners` (near one of four, a choice among four) or
    /// `anywhere` (a point to read, as a trace task's).
    #[arg(long, default_value = "corners", value_parser = parse_targets)]
    targets: trainer::synthetic::Targets,
    /// Train nothing: join the runs of these `--json` outputs (comma-separated; runs of one
    /// setting made apart, say other seeds on other hosts) and print them as one.
    #[arg(long, value_delimiter = ',', value_name = "FILE")]
    merge: Vec<std::path::PathBuf>,
    /// Change one setting of the benchmark's configuration, `section.field=value` (for
    /// example `train.lr=3e-4` or `model.width=64`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<String>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `g2a bench train`.
#[derive(Debug, Args)]
pub struct TrainBenchArgs {
    /// A built-in configuration (tiny, paper) or a TOML file.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Training steps timed.
    #[arg(long, default_value_t = 20)]
    steps: u64,
    /// Inference calls timed per batch size.
    #[arg(long, default_value_t = 20)]
    repeats: usize,
    /// Thread counts to run at, comma-separated (0: every core).
    #[arg(long, value_delimiter = ',', default_value = "1,0")]
    threads: Vec<usize>,
    /// Samples per training step (default: the configuration's).
    #[arg(long)]
    batch: Option<usize>,
    /// Change one setting of the configuration, `section.field=value` (for example
    /// `train.episode_samples=4`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<String>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `g2a bench scheduler`.
#[derive(Debug, Args)]
pub struct SchedulerBenchArgs {
    /// No-op tasks per run.
    #[arg(long, default_value_t = 2000)]
    tasks: u32,
    /// Worker counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    workers: Vec<usize>,
    /// Size of the transferred blob, MiB.
    #[arg(long, default_value_t = 256)]
    blob_mib: usize,
    /// Also run every worker count as worker daemon processes (`g2a worker`, one slot
    /// each), as a cluster runs them.
    #[arg(long)]
    daemons: bool,
    /// Repeats of the failover measurement: how long a task waits for another worker
    /// daemon after its own is killed (SIGKILL) or frozen (SIGSTOP); 0 for none.
    #[arg(long, default_value_t = 0)]
    failover: usize,
    /// Leases each worker holds ahead of its slot (`g2a worker --prefetch`); 0 for none.
    #[arg(long, default_value_t = 16)]
    prefetch: u32,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `g2a bench expert`.
#[derive(Debug, Args)]
pub struct ExpertBenchArgs {
    #[command(flatten)]
    suite: super::sim::SuiteArg,
    /// Seeds per task.
    #[arg(long, default_value_t = 100)]
    seeds: u64,
    /// Benchmark the teleop operator instead of the expert.
    #[arg(long)]
    teleop: bool,
    /// Threads; default: all cores.
    #[arg(long)]
    threads: Option<usize>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `g2a bench sim`.
#[derive(Debug, Args)]
pub struct SimBenchArgs {
    #[command(flatten)]
    suite: super::sim::SuiteArg,
    /// Repeats; figures are medians.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs a benchmark.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Sim(a) => {
            let suite = a.suite.load()?;
            eprintln!("benchmarking the simulator ({} repeats, single thread)...", a.repeats);
            let b = ::bench::sim::run(&suite, a.repeats, 1)?;
            if a.json {
                outln!("{}", serde_json::to_string_pretty(&b)?)?;
            } else {
                outln!("physics steps/s            {:>10.0}", b.physics_steps_per_sec)?;
                outln!("control steps/s (no render) {:>9.1}", b.control_steps_per_sec)?;
                outln!("frames/s 128x128            {:>9.1}", b.frames_per_sec_128)?;
                outln!("frames/s 224x224            {:>9.1}", b.frames_per_sec_224)?;
                outln!("frames/s 128x128 shadows+MSAA {:>7.1}", b.frames_per_sec_128_shadows)?;
                outln!(
                    "expert episodes/s per core  {:>9.2}  ({:.1} steps each; physics {:.0}%, render {:.0}%)",
                    b.expert_episodes_per_sec,
                    b.mean_episode_steps,
                    b.physics_share * 100.0,
                    b.render_share * 100.0
                )?;
                outln!("(medians of {} repeats)", b.repeats)?;
            }
            Ok(())
        }
        BenchCommand::Expert(a) => expert(a),
        BenchCommand::Eval(a) => super::bench_eval::run(a),
        BenchCommand::Follow(a) => follow(a),
        BenchCommand::Train(a) => train(a),
        BenchCommand::Scheduler(a) => {
            eprintln!("benchmarking the scheduler on an in-process loopback cluster...");
            let probe_dir = tempfile::tempdir()?;
            let fsync_before = super::bench_scheduler::fsync_p50_us(probe_dir.path())?;
            let figures =
                super::bench_scheduler::run(a.tasks, &a.workers, a.blob_mib, true, a.daemons, a.prefetch, a.failover)?;
            let (mut rows, up, down, failover) = (figures.rows, figures.up, figures.down, figures.failover);
            // The same runs flushing every call under the lock, for the ratio.
            rows.extend(super::bench_scheduler::run(a.tasks, &a.workers, 0, false, false, a.prefetch, 0)?.rows);
            let fsync_after = super::bench_scheduler::fsync_p50_us(probe_dir.path())?;
            if a.json {
                outln!(
                    "{}",
                    serde_json::to_string_pretty(&serde_json::json!({
                        "runs": rows, "blob_mib": a.blob_mib, "upload_mb_per_sec": up, "download_mb_per_sec": down,
                        "fsync_p50_us_before": fsync_before, "fsync_p50_us_after": fsync_after,
                        "failover": failover,
                    }))?
                )?;
            } else {
                outln!("disk: 4 KiB write + fdatasync p50 {fsync_before:.0} us before, {fsync_after:.0} us after")?;
                for r in &rows {
                    outln!(
                        "{:>2} {}, {}: {:>7.0} no-op tasks/s ({} tasks); lease round trip p50 {:.0} us, p99 {:.0} us",
                        r.workers,
                        if r.daemons { "worker daemons" } else { "workers       " },
                        if r.group_commit { "group commit " } else { "flush per call" },
                        r.tasks_per_sec,
                        r.tasks,
                        r.lease_rtt_p50_us,
                        r.lease_rtt_p99_us
                    )?;
                }
                if a.blob_mib > 0 {
                    outln!("artifact of {} MiB: upload {up:.0} MB/s, download {down:.0} MB/s", a.blob_mib)?;
                }
                let ms = |v: &[f64]| v.iter().map(|m| format!("{m:.0}")).collect::<Vec<_>>().join(", ");
                if !failover.killed_ms.is_empty() {
                    outln!(
                        "failover: a task leased again {} ms after its worker was killed (SIGKILL)",
                        ms(&failover.killed_ms)
                    )?;
                    outln!(
                        "failover: a task leased again {} ms after its worker was frozen (SIGSTOP)",
                        ms(&failover.frozen_ms)
                    )?;
                }
            }
            Ok(())
        }
        BenchCommand::Datagen(a) => {
            let suite = a.suite.load()?;
            eprintln!("benchmarking generation and tracking ({} repeats)...", a.repeats);
            let b = ::bench::sim::data(&suite, a.repeats)?;
            if a.json {
                outln!("{}", serde_json::to_string_pretty(&b)?)?;
            } else {
                outln!(
                    "generated videos/s per core       {:>8.2}  ({:.0} frames/s; 32 frames, 128x128)",
                    b.videos_per_sec,
                    b.video_frames_per_sec
                )?;
                outln!("  with simulator truth             {:>8.2}", b.videos_with_truth_per_sec)?;
                outln!("exact track point-frames/s        {:>8.0}", b.exact_point_frames_per_sec)?;
                outln!("Lucas-Kanade point-frames/s       {:>8.0}", b.lk_point_frames_per_sec)?;
                outln!(
                    "LK error vs exact (uniform points) median {:.2} px, p90 {:.2} px, kept {:.0}%",
                    b.lk_median_px,
                    b.lk_p90_px,
                    b.lk_kept * 100.0
                )?;
                outln!("(medians of {} repeats)", b.repeats)?;
            }
            Ok(())
        }
    }
}

fn expert(a: ExpertBenchArgs) -> anyhow::Result<()> {
    use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
    let suite = a.suite.load()?;
    let op = if a.teleop { sim_workers::OperatorKind::Teleop } else { sim_workers::OperatorKind::Expert };
    let threads = a.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let bar = super::progress_bar(a.seeds * suite.tasks.len() as u64, op.as_str(), "episodes");
    let start = std::time::Instant::now();
    let rows = ::bench::sim::operator_success(&suite, 0..a.seeds, op, threads, &|| bar.inc(1))?;
    bar.finish_and_clear();
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&rows)?)?;
        return Ok(());
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(["task", "split", "success", "rate", "mean steps"]);
    for r in &rows {
        t.add_row([
            r.task.clone(),
            r.split.clone(),
            format!("{}/{}", r.successes, r.episodes),
            format!("{:.0}%", 100.0 * f64::from(r.successes) / f64::from(r.episodes)),
            format!("{:.1}", r.mean_steps),
        ]);
    }
    outln!("{t}")?;
    outln!(
        "{} over {} seeds per task in {:.0} s on {threads} threads",
        op.as_str(),
        a.seeds,
        start.elapsed().as_secs_f64()
    )?;
    Ok(())
}

/// `g2a bench follow`.
fn follow(a: FollowBenchArgs) -> anyhow::Result<()> {
    let b = if a.merge.is_empty() { follow_train(&a)? } else { follow_merge(&a)? };
    follow_print(&b, a.json)
}

/// `g2a bench follow --merge`: runs made apart, joined.
fn follow_merge(a: &FollowBenchArgs) -> anyhow::Result<::bench::follow::FollowBench> {
    if !a.settings.is_empty() {
        anyhow::bail!(
            "--set changes training, and --merge trains nothing; merge the outputs of runs made with the setting"
        );
    }
    let mut parts = Vec::with_capacity(a.merge.len());
    for path in &a.merge {
        let text = std::fs::read_to_string(path).map_err(|e| {
            anyhow::anyhow!("reading {}: {e}; --merge takes files of `g2a bench follow --json`", path.display())
        })?;
        let b: ::bench::follow::FollowBench = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{} is not a `g2a bench follow --json` output: {e}", path.display()))?;
        parts.push((path.display().to_string(), b));
    }
    ::bench::follow::FollowBench::merge(parts).map_err(anyhow::Error::msg)
}

/// `g2a bench follow`, training.
fn follow_train(a: &FollowBenchArgs) -> anyhow::Result<::bench::follow::FollowBench> {
    let mut config = ::bench::follow::follow_config(a.steps)?;
    for s in &a.settings {
        config = config.with_setting(s)?;
    }
    let steps = config.train.steps;
    // Only the last checkpoint is read, whatever the settings did to the step count.
    config.train.checkpoint_every = steps;
    if steps < 80 {
        anyhow::bail!("--steps {steps} is too few for a loss curve; use 80 or more");
    }
    if a.seeds.is_empty() {
        anyhow::bail!("--seeds is empty; give one or more training seeds, for example --seeds 0,1,2");
    }
    let batch = config.train.batch;
    if a.demos < batch {
        anyhow::bail!("--demos {} is too few for a batch of {batch}; use {batch} or more", a.demos);
    }
    for v in &a.variants {
        trainer::Variant::named(v)?;
    }
    eprintln!(
        "training {} with seeds {:?} on {} synthetic demos whose target ({:?}) only the video shows, {steps} steps each{}...",
        a.variants.join(", "),
        a.seeds,
        a.demos,
        a.targets,
        if a.settings.is_empty() { String::new() } else { format!(" ({})", a.settings.join(", ")) }
    );
    let dir = tempfile::tempdir()?;
    Ok(::bench::follow::follow(&config, &a.variants, &a.seeds, a.demos, a.targets, dir.path())?)
}

fn parse_targets(s: &str) -> Result<trainer::synthetic::Targets, String> {
    match s {
        "corners" => Ok(trainer::synthetic::Targets::Corners),
        "anywhere" => Ok(trainer::synthetic::Targets::Anywhere),
        other => Err(format!("`{other}` is not a kind of targets; use corners or anywhere")),
    }
}

/// The follow benchmark's tables, or its JSON.
fn follow_print(b: &::bench::follow::FollowBench, json: bool) -> anyhow::Result<()> {
    let steps = b.steps;
    let pairs: Vec<serde_json::Value> = b
        .pairs()
        .into_iter()
        .map(|p| {
            let p_value = report::mcnemar_exact(p.only_a as u64, p.only_b as u64);
            let mut v = serde_json::to_value(&p).expect("a pair serialises");
            v["mcnemar_p"] = serde_json::json!(p_value);
            v
        })
        .collect();
    if json {
        let mut v = serde_json::to_value(b)?;
        v["pairs"] = serde_json::Value::Array(pairs);
        outln!("{}", serde_json::to_string_pretty(&v)?)?;
        return Ok(());
    }
    let mark = |k: usize| (k as u64 + 1) * steps / 8;
    let mut t = Table::new();
    let mut header = vec!["variant".to_string(), "seed".to_string(), "seconds".to_string()];
    header.extend((0..8).map(|k| format!("bc @{}", mark(k))));
    header.push("left the plateau by".into());
    let norms = b.runs.iter().any(|r| !r.grad_norm.is_empty());
    if norms {
        header.push(format!("grad norm @{} / @{}", mark(0), mark(7)));
    }
    t.load_preset(UTF8_FULL_CONDENSED).set_header(header);
    for r in &b.runs {
        let mut row = vec![r.variant.clone(), r.seed.to_string(), format!("{:.0}", r.seconds)];
        row.extend(r.loss.iter().map(|l| format!("{l:.2}")));
        row.push(match (r.left_plateau_at(b.input_free_loss), r.ends_off_plateau(b.input_free_loss)) {
            (Some(k), true) => format!("step {}", mark(k)),
            (Some(k), false) => format!("step {}, back on it at the end", mark(k)),
            (None, _) => "-".into(),
        });
        if norms {
            row.push(match (r.grad_norm.first(), r.grad_norm.last()) {
                (Some(a), Some(z)) => format!("{a:.2} / {z:.2}"),
                _ => "-".into(),
            });
        }
        t.add_row(row);
    }
    outln!("{t}")?;
    outln!(
        "bc @N: mean behaviour-cloning loss over the 10% of steps before step N. A policy that ignores its inputs does no better than {:.2} on these demos (the entropy of their actions: the plateau); a run has left it where its loss is {:.0}% below that. rt1 can learn the target only from the robot's own motion, so a variant that also reads where the video's hand goes can end below rt1's",
        b.input_free_loss,
        ::bench::follow::PLATEAU_DROP * 100.0
    )?;
    if norms {
        outln!(
            "grad norm @N: the median, over the same steps, of the norm of all gradients together, before clipping"
        )?;
    }
    if pairs.is_empty() {
        return Ok(());
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header([
        "a",
        "b",
        "seeds",
        "off the plateau at the end: only a",
        "only b",
        "McNemar exact p",
        "a ends lower",
    ]);
    for (p, v) in b.pairs().iter().zip(&pairs) {
        t.add_row([
            p.a.clone(),
            p.b.clone(),
            p.seeds.to_string(),
            p.only_a.to_string(),
            p.only_b.to_string(),
            format!("{:.3}", v["mcnemar_p"].as_f64().unwrap_or(f64::NAN)),
            format!("{} of {}", p.a_lower, p.seeds),
        ]);
    }
    outln!("{t}")?;
    outln!(
        "paired by training seed: at one seed, variants of one conditioning (gen2act and gen2act-notrack) start from the same policy weights and see the same batches, so they differ by the track loss alone"
    )?;
    Ok(())
}

/// `g2a bench train`.
fn train(a: TrainBenchArgs) -> anyhow::Result<()> {
    let mut cfg = trainer::TrainerConfig::named_or_file(&a.config)?;
    if let Some(b) = a.batch {
        cfg = cfg.with_setting(&format!("train.batch={b}"))?;
    }
    for s in &a.settings {
        cfg = cfg.with_setting(s)?;
    }
    eprintln!("benchmarking training and inference of `{}` on synthetic demos...", cfg.name);
    let dir = tempfile::tempdir()?;
    let b = ::bench::train::run(&cfg, a.steps, a.repeats, &a.threads, dir.path())?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&b)?)?;
        return Ok(());
    }
    outln!(
        "config {} on {} (batch {} in episodes of {}, {} inference parameters, {:.3} GFLOP forward per training sample)",
        b.config,
        b.backend,
        b.batch,
        b.episode_samples,
        b.inference_params,
        b.forward_gflop_per_sample
    )?;
    let mut rates = Table::new();
    rates.load_preset(UTF8_FULL_CONDENSED).set_header(vec!["sgemm", "m x n x k", "threads", "GFLOP/s"]);
    for r in &b.sgemm {
        let shape = format!("{} ({} x {} x {})", r.shape.name, r.shape.m, r.shape.n, r.shape.k);
        rates.add_row(vec![r.library.to_string(), shape, r.threads.to_string(), format!("{:.1}", r.gflops)]);
    }
    outln!("{rates}")?;
    if let Some(why) = &b.openblas_missing {
        outln!("(no OpenBLAS in the yardstick: {why})")?;
    }
    let mut runs = Table::new();
    runs.load_preset(UTF8_FULL_CONDENSED).set_header(vec![
        "threads",
        "step s",
        "train samples/s",
        "train GFLOP/s",
        "of sgemm",
        "actions/s b1",
        "actions/s b32",
        "infer GFLOP/s b32",
        "of sgemm",
        "data wait",
        "backend 512^3",
    ]);
    for r in &b.runs {
        runs.add_row(vec![
            r.threads.to_string(),
            format!("{:.3}", r.step_seconds),
            format!("{:.1}", r.train_samples_per_s),
            format!("{:.1}", r.train_gflops),
            format!("{:.0}%", 100.0 * r.train_share_of_sgemm),
            format!("{:.0}", r.act_per_s_batch1),
            format!("{:.0}", r.act_per_s_batch32),
            format!("{:.1}", r.act_gflops_batch32),
            format!("{:.0}%", 100.0 * r.act_share_of_sgemm),
            format!("{:.1}%", 100.0 * r.data_wait_share),
            format!("{:.1}", r.backend_matmul_gflops),
        ]);
    }
    outln!("{runs}")?;
    outln!(
        "(\"of sgemm\": the share of the fastest 1024^3 sgemm above on as many threads; peak resident memory {:.2} GiB, the training's estimate {:.2} GiB)",
        b.peak_resident_bytes as f64 / f64::from(1u32 << 30),
        b.estimated_training_bytes / f64::from(1u32 << 30)
    )?;
    Ok(())
}
