//! A Stage I step with the batch split into 1, 2, 4 and 8 micro-batches
//! ([`actgaze_train::parallel`]), alternating A/B in one process, at the quick preset's size.
//!
//! `cargo run --release -p actgaze-bench --example shards [-- CONFIG ROUNDS]`

use std::path::PathBuf;

use actgaze_bench::{Case, Fixture, alternate};
use actgaze_core::ExperimentConfig;
use actgaze_train::grads::clip_global_norm;
use actgaze_train::parallel::action_grads;
use actgaze_train::schedule::learning_rate;
use actgaze_train::stage_loop::make_optimizer;
use burn::tensor::Device;
use clap::Parser;

// The allocator of the xtask binary, so the times match a real run's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Times a Stage I step split into 1, 2, 4 and 8 micro-batches, alternating in one process.
#[derive(Debug, Parser)]
struct Args {
    /// The experiment config.
    #[arg(default_value = "configs/quick.toml")]
    config: PathBuf,
    /// Rounds of the alternation (one iteration of each case per round).
    #[arg(default_value_t = 4)]
    rounds: usize,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let Args { config, rounds } = Args::parse();
    let cfg = ExperimentConfig::load(&config)?;
    let fx = Fixture::new(cfg, Device::flex())?;
    let o = fx.cfg.stage1.optim.clone();
    let lr = learning_rate(o.warmup_steps, &o);
    let step = |shards: usize| {
        let mut net = fx.init.clone();
        let mut optim = make_optimizer(&o);
        let fx = &fx;
        let o = o.clone();
        move || {
            let (grads, _) =
                action_grads(&net, &fx.batch_train.obs, &fx.flow_train, shards).expect("grads");
            let (grads, _) = clip_global_norm(&net, grads, o.grad_clip);
            net = optim.step(lr, net.clone(), grads);
        }
    };
    let timings = alternate(
        "stage1 step by shards",
        vec![
            Case::new("1 shard", step(1)),
            Case::new("2 shards", step(2)),
            Case::new("4 shards", step(4)),
            Case::new("8 shards", step(8)),
        ],
        rounds,
        1,
    );
    let base = timings[0].median();
    for t in &timings {
        println!(
            "{:<10} {:>8.1} ms  speedup {:.2}x",
            t.name,
            t.median() * 1e3,
            base / t.median()
        );
    }
    Ok(())
}
