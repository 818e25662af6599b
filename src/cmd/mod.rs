//! One module per top-level subcommand.

/// `println!` for the commands' output: returns the write's error instead of panicking, and a
/// reader that stops early (`| head`) is not an error (see [`write_stdout`]).
macro_rules! outln {
    () => {
        $crate::cmd::write_stdout(b"\n")
    };
    ($($arg:tt)*) => {
        $crate::cmd::write_stdout(format!("{}\n", format_args!($($arg)*)).as_bytes())
    };
}

pub mod artifacts;
pub mod bench;
pub mod bench_eval;
pub mod bench_scheduler;
pub mod certs;
pub mod cluster;
pub mod datagen;
pub mod demo;
pub mod executors;
pub mod observe;
pub mod report;
pub mod run;
pub mod sim;
pub mod train;

/// The `--log-format` this process logs in (`human` or `json`), which `g2a run` passes on to
/// the worker daemons it starts.
pub static LOG_FORMAT: std::sync::OnceLock<&'static str> = std::sync::OnceLock::new();

/// A progress bar for `len` items: `what` names the work, `unit` the items.
pub fn progress_bar(len: u64, what: &str, unit: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    let template = format!("{{spinner}} {what} [{{bar:30}}] {{pos}}/{{len}} {unit} ({{per_sec}}, eta {{eta}}) {{msg}}");
    if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// `h:mm:ss` of a wall time.
pub fn clock(d: std::time::Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Writes `bytes` to standard output. A reader that stops early (`| head`) is not an error:
/// what it did not read is not wanted.
pub fn write_stdout(bytes: &[u8]) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    match out.write_all(bytes).and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => anyhow::Context::context(r, "writing to standard output"),
    }
}

/// Writes `out` whole or not at all: `write` fills a `.part` file beside it, renamed over
/// `out` once complete, so a failed or interrupted write never leaves a truncated file
/// under the name asked for.
pub fn write_whole(
    out: &std::path::Path,
    write: impl FnOnce(&std::path::Path) -> std::io::Result<()>,
) -> anyhow::Result<()> {
    use anyhow::Context as _;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let part = out.with_extension("part");
    write(&part).with_context(|| format!("writing {}", part.display()))?;
    std::fs::rename(&part, out).with_context(|| format!("writing {}", out.display()))
}
