//! Runs one timed step of `actgaze_bench::Fixture` in a loop, for a sampling profiler:
//!
//! ```text
//! cargo build --release -p actgaze-bench --example profile
//! perf record -e cpu-clock -F 499 --call-graph dwarf -o perf.data -- \
//!     target/release/examples/profile stage1 configs/quick.toml 20
//! perf report -i perf.data --no-children --sort symbol
//! ```
//!
//! Steps: `stage1` (a Stage I step with the config's micro-batches), `stage1-whole` (the same
//! batch in one piece), `stage1-cached` (a Stage I step with the ViT frozen, from cached vision
//! tokens, as the quick preset trains), `stage2` (relevance estimate and gaze-head step), `stage3` (PCGrad),
//! `forward` (a clean inference forward pass). The fixture is built before the loop, so the
//! profile is dominated by the step.

use std::path::PathBuf;
use std::time::Instant;

use actgaze_bench::Fixture;
use actgaze_core::ExperimentConfig;
use burn::tensor::Device;
use clap::{Parser, ValueEnum};

// The allocator of the xtask binary, so the profile matches a real run's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The step to run in a loop.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum Step {
    /// A Stage I step with the config's micro-batches.
    Stage1,
    /// The same batch in one piece.
    Stage1Whole,
    /// A Stage I step with the ViT frozen, from cached vision tokens.
    Stage1Cached,
    /// The relevance estimate and gaze-head step.
    Stage2,
    /// A Stage III step with PCGrad.
    Stage3,
    /// A clean inference forward pass.
    Forward,
}

impl std::fmt::Display for Step {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let value = self
            .to_possible_value()
            .expect("every step is a possible value (none is skipped)");
        f.write_str(value.get_name())
    }
}

/// Runs one timed step of the bench fixture in a loop, for a sampling profiler.
#[derive(Debug, Parser)]
struct Args {
    /// The step to run.
    #[arg(value_name = "STEP")]
    which: Step,
    /// The experiment config.
    #[arg(default_value = "configs/quick.toml")]
    config: PathBuf,
    /// How long to run the step, in seconds.
    #[arg(default_value_t = 20.0)]
    seconds: f64,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let Args {
        which,
        config,
        seconds,
    } = Args::parse();
    let cfg = ExperimentConfig::load(&config)?;
    let fx = Fixture::new(cfg, Device::flex())?;
    let mut step: Box<dyn FnMut() + '_> = match which {
        Step::Stage1 => Box::new(fx.stage1_step()),
        Step::Stage1Whole => Box::new(fx.stage1_step_sharded(1)),
        Step::Stage2 => {
            let mut s = fx.stage2_step()?;
            Box::new(move || {
                let _ = s();
            })
        }
        Step::Stage1Cached => Box::new(fx.stage1_frozen_step(true)?),
        Step::Stage3 => Box::new(fx.stage3_step(true)?),
        Step::Forward => Box::new(fx.clean_forward()),
    };
    step();
    let started = Instant::now();
    let mut n = 0usize;
    while started.elapsed().as_secs_f64() < seconds {
        step();
        n += 1;
    }
    let per = started.elapsed().as_secs_f64() / n.max(1) as f64;
    println!("{which}: {n} steps, {:.1} ms per step", per * 1e3);
    Ok(())
}
