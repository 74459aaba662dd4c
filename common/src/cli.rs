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
