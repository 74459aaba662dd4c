//! What every binary's `main` does first.

use std::process::ExitCode;

/// Parses the command line; on a usage error prints clap's message and gives exit code 64
/// (`--help` and `--version` print and give 0).
pub fn parse_args<P: clap::Parser>() -> Result<P, ExitCode> {
    P::try_parse().map_err(|e| {
        let code = if e.use_stderr() { 64 } else { 0 };
        let _ = e.print();
        ExitCode::from(code)
    })
}

/// How a binary writes its log (to stderr).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// One line per event: time, level, the open spans and the message.
    #[default]
    Human,
    /// One JSON object per event (time, level, fields, spans), for log collectors.
    Json,
}

/// Starts logging to stderr in `format`: `info` and above unless `RUST_LOG` says otherwise
/// (`RUST_LOG=debug` adds the offline stage's progress).
pub fn init_logs(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(|| LogWriter).with_target(false);
    // A second call (a test that runs two mains) keeps the first subscriber.
    let _ = match format {
        LogFormat::Human => builder.with_ansi(false).try_init(),
        LogFormat::Json => builder.json().with_current_span(true).with_span_list(true).try_init(),
    };
}

/// The progress bar the log prints above, while one is drawn.
static BAR: std::sync::Mutex<Option<indicatif::ProgressBar>> = std::sync::Mutex::new(None);

/// stderr, with the progress bar (if one is drawn) lifted while a log line is written: each
/// event reaches it as one write (tracing-subscriber formats an event, then writes it).
struct LogWriter;

impl std::io::Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let bar = BAR.lock().unwrap_or_else(|p| p.into_inner()).clone();
        match bar {
            Some(bar) => bar.suspend(|| std::io::stderr().write_all(buf)).map(|()| buf.len()),
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// A progress bar of `len` steps on stderr, when stderr is a terminal (`None` otherwise: the
/// log's plain lines say the progress then). The log prints above it; dropping it clears it.
pub fn progress_bar(len: u64, template: &str) -> Option<Bar> {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return None;
    }
    let style = indicatif::ProgressStyle::with_template(template).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    let bar = indicatif::ProgressBar::new(len).with_style(style);
    bar.enable_steady_tick(std::time::Duration::from_millis(500));
    *BAR.lock().unwrap_or_else(|p| p.into_inner()) = Some(bar.clone());
    Some(Bar(bar))
}

/// The bar [`progress_bar`] drew; cleared when dropped.
#[derive(Debug)]
pub struct Bar(pub indicatif::ProgressBar);

impl Drop for Bar {
    fn drop(&mut self) {
        self.0.finish_and_clear();
        *BAR.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
}
