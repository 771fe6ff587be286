//! Where the libraries' log lines go: the workspace's libraries report through the `tracing`
//! facade and print nothing themselves; the binaries install this subscriber once.
//!
//! Each event is written as its bare message, the way the lines have always read: info and
//! below to stdout, warnings and errors to stderr. The training loop hides its progress bar
//! (stderr, on a terminal) while a line is written, so lines land above the bar.

use tracing::Level;
use tracing_subscriber::fmt::writer::MakeWriterExt;

/// Installs the command line's subscriber for the process (info and above). A library user who
/// wants the lines elsewhere, or not at all, installs their own subscriber instead.
///
/// # Errors
/// When a global subscriber is already installed.
pub fn init_logging() -> anyhow::Result<()> {
    let writer = std::io::stderr
        .with_max_level(Level::WARN)
        .or_else(std::io::stdout);
    tracing_subscriber::fmt()
        .with_max_level(Level::INFO)
        .without_time()
        .with_level(false)
        .with_target(false)
        .with_ansi(false)
        .with_writer(writer)
        .try_init()
        .map_err(|e| anyhow::anyhow!("installing the log subscriber: {e}"))
}
