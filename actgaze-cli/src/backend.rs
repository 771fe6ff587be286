//! Backend selection: `--backend auto|cpu|wgpu`.
//!
//! `cpu` is burn-flex (pure Rust, SIMD, rayon). `wgpu` exists only in builds with the `wgpu`
//! feature (`cargo xtask-gpu ...`, or `cargo install --path actgaze-cli --features wgpu`).
//! `auto` takes wgpu when it is compiled in and an adapter initializes, and otherwise the CPU
//! backend with a one-line notice.

use actgaze_pipeline::Compute;
use burn::tensor::Device;

/// The backend asked for on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    /// wgpu when compiled in and an adapter exists, else the CPU.
    Auto,
    /// burn-flex on the CPU.
    Cpu,
    /// burn's wgpu backend (needs a build with `--features wgpu`).
    Wgpu,
}

/// Sets the size of the global compute pool (burn-flex runs on rayon's global pool). `0` keeps
/// rayon's default: `RAYON_NUM_THREADS`, or one thread per core.
pub fn init_threads(threads: usize) -> anyhow::Result<()> {
    if threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .map_err(|e| anyhow::anyhow!("cannot size the thread pool to {threads}: {e}"))?;
    }
    Ok(())
}

/// Resolves `choice` into a device.
///
/// # Errors
/// `wgpu` in a build without the `wgpu` feature, or when no adapter initializes.
pub fn select(choice: BackendChoice) -> anyhow::Result<Compute> {
    let threads = rayon::current_num_threads();
    let cpu = || Compute {
        device: Device::flex(),
        name: "flex",
        description: format!("cpu ({} logical cores)", num_cores()),
        threads,
    };
    match choice {
        BackendChoice::Cpu => Ok(cpu()),
        BackendChoice::Wgpu => wgpu(threads),
        BackendChoice::Auto => match wgpu(threads) {
            Ok(selected) => Ok(selected),
            Err(why) => {
                eprintln!("notice: using the CPU backend (flex): {why}");
                Ok(cpu())
            }
        },
    }
}

fn num_cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

#[cfg(feature = "wgpu")]
fn wgpu(threads: usize) -> anyhow::Result<Compute> {
    let device = Device::wgpu_options()
        .init()
        .map_err(|e| anyhow::anyhow!("no wgpu adapter could be initialized: {e}"))?;
    Ok(Compute {
        description: format!("{device:?}"),
        device,
        name: "wgpu",
        threads,
    })
}

#[cfg(not(feature = "wgpu"))]
fn wgpu(_threads: usize) -> anyhow::Result<Compute> {
    anyhow::bail!(
        "this build has no wgpu backend; for GPUs run `cargo xtask-gpu ...` or install with \
         `cargo install --path actgaze-cli --features wgpu`"
    )
}
