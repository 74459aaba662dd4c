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
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false);
    // A second call (a test that runs two mains) keeps the first subscriber.
    let _ = match format {
        LogFormat::Human => builder.with_ansi(false).try_init(),
        LogFormat::Json => builder.json().with_current_span(true).with_span_list(true).try_init(),
    };
}
