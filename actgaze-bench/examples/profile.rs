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

use std::time::Instant;

use actgaze_bench::Fixture;
use actgaze_core::ExperimentConfig;
use burn::tensor::Device;

// The allocator of the xtask binary, so the profile matches a real run's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage =
        "usage: profile stage1|stage1-whole|stage1-cached|stage2|stage3|forward [CONFIG] [SECONDS]";
    let which = args.get(1).ok_or(usage)?.clone();
    let config = args.get(2).map_or("configs/quick.toml", String::as_str);
    let seconds: f64 = args.get(3).map_or(Ok(20.0), |s| s.parse())?;
    let cfg = ExperimentConfig::load(config.as_ref())?;
    let fx = Fixture::new(cfg, Device::flex())?;
    let mut step: Box<dyn FnMut() + '_> = match which.as_str() {
        "stage1" => Box::new(fx.stage1_step()),
        "stage1-whole" => Box::new(fx.stage1_step_sharded(1)),
        "stage2" => {
            let mut s = fx.stage2_step()?;
            Box::new(move || {
                let _ = s();
            })
        }
        "stage1-cached" => Box::new(fx.stage1_frozen_step(true)?),
        "stage3" => Box::new(fx.stage3_step(true)?),
        "forward" => Box::new(fx.clean_forward()),
        _ => return Err(usage.into()),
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
