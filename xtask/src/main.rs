//! `cargo xtask`: the actgaze command line inside a clone (`train | eval | reproduce | render |
//! demos | dataset | bench | explain`, exactly `actgaze-cli`'s, which the installed `actgaze`
//! binary also runs) and the repository's chores (`tidy`). Nothing imports this crate.

mod tidy;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

// Training allocates and frees many short-lived tensors per step; mimalloc cuts the time the
// system allocator spends in the kernel returning and faulting pages.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// ActGaze: teach a VLA policy where to look, from its own action loss.
#[derive(Debug, Parser)]
#[command(name = "cargo xtask", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    #[command(flatten)]
    User(actgaze_cli::Command),
    /// Check crate docs, formatting, the docs' relative links and machine paths.
    Tidy,
}

/// The workspace root (the parent of this crate's manifest directory).
fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::User(command) => {
            actgaze_cli::init_logging().and_then(|()| actgaze_cli::run(command))
        }
        Command::Tidy => tidy::run(&workspace_root()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cli_definition_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}
