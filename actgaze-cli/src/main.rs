//! `actgaze`: the installed command line (`cargo install --path actgaze-cli`). The commands and
//! their options are [`actgaze_cli::Command`]'s, the same as `cargo xtask`'s in a clone.

use std::process::ExitCode;

use clap::Parser;

// Training allocates and frees many short-lived tensors per step; mimalloc cuts the time the
// system allocator spends in the kernel returning and faulting pages.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// ActGaze: teach a VLA policy where to look, from its own action loss.
#[derive(Debug, Parser)]
#[command(name = "actgaze", version)]
struct Cli {
    #[command(subcommand)]
    command: actgaze_cli::Command,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match actgaze_cli::init_logging().and_then(|()| actgaze_cli::run(cli.command)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
