//! Simulator throughput: three-view frames per second at 64 and 224 pixels (one thread and all
//! threads), and demonstration episodes per second.
//!
//! `CARGO_TARGET_DIR=/work/target-sim cargo bench -p actgaze-sim --bench sim`

#![allow(missing_docs)]

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, NormKind, TaskName};
use actgaze_sim::{Dataset, Episode, Expert};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rayon::prelude::*;

/// Episodes advanced to their aligning phase, so that every view shows the object and target.
fn aligned_episodes(cfg: &SimConfig, n: usize) -> Vec<Episode> {
    (0..n as u64)
        .map(|seed| {
            let task = TaskName::ALL[seed as usize % 4];
            let mut ep = Episode::new(task, Condition::Clean, seed, cfg);
            let mut ex = Expert::new(seed, cfg.expert_noise);
            for _ in 0..22 {
                let a = ex.act(&ep);
                ep.step(&a.executed);
            }
            ep
        })
        .collect()
}

fn frames(c: &mut Criterion) {
    for side in [64usize, 224] {
        let cfg = SimConfig {
            image_side: side,
            ..SimConfig::default()
        };
        let eps = aligned_episodes(&cfg, 16);
        let mut g = c.benchmark_group(format!("frames_{side}px"));
        g.throughput(Throughput::Elements(eps.len() as u64));
        g.bench_function("one_thread", |b| {
            b.iter(|| eps.iter().map(|e| e.frame().rgb.len()).sum::<usize>())
        });
        g.bench_function("all_threads", |b| {
            b.iter(|| eps.par_iter().map(|e| e.frame().rgb.len()).sum::<usize>())
        });
        g.finish();
    }
}

fn episodes(c: &mut Criterion) {
    let cfg = SimConfig::default();
    let mut g = c.benchmark_group("demonstrations_64px");
    g.sample_size(10);
    g.throughput(Throughput::Elements(8));
    g.bench_function("generate_8_episodes", |b| {
        b.iter(|| {
            Dataset::generate(TaskName::Lego, 8, 0, &cfg, NormKind::ZScore).map(|d| d.frames())
        })
    });
    g.finish();
}

criterion_group!(benches, frames, episodes);
criterion_main!(benches);
