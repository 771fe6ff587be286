//! Simulator throughput: three-view frames per second at 64 and 224 pixels (one thread and all
//! threads), and demonstration episodes per second.
//!
//! `cargo bench -p actgaze-sim --bench sim`

#![allow(missing_docs)]

use actgaze_core::config::SimConfig;
use actgaze_core::{NormKind, TaskName};
use actgaze_sim::{Dataset, aligned_episodes};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rayon::prelude::*;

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
