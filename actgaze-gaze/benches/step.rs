//! One Stage II gaze step at the quick preset's sizes (batch 16, three views, tokens of width 64,
//! hidden 128, two hidden layers, K = 2): the head's forward alone (the baseline), forward plus
//! the gaze loss, and forward, loss and backward. Compare the three in the same run.
//!
//! `cargo bench -p actgaze-gaze --bench step`

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use actgaze_core::CandidateSet;
use actgaze_gaze::{
    GazeHeadConfig, GazeInput, GazeLossConfig, GazeLossInput, GazeTargets, SampledCandidates,
};
use burn::tensor::{Device, Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

const B: usize = 16;
const V: usize = 3;
const D: usize = 64;
const CTX: usize = 64;

fn step(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let head = GazeHeadConfig::new(D, CTX, V)
        .with_zero_init_output(false)
        .init(&device)
        .expect("valid");
    let loss = GazeLossConfig::new().init().expect("valid");
    let tokens = Tensor::<3>::random([B, V * 256, D], Distribution::Normal(0.0, 1.0), &device);
    let context = Tensor::<2>::random([B, CTX], Distribution::Normal(0.0, 1.0), &device);
    let set = CandidateSet::new(2, 2).expect("valid");
    let sampled: Vec<Vec<Vec<usize>>> = (0..B)
        .map(|b| {
            (0..V)
                .map(|v| vec![(b + v) % 64, (b + v + 17) % 64])
                .collect()
        })
        .collect();
    let sampled = SampledCandidates::new(&set, &sampled).expect("valid");
    let targets =
        GazeTargets::new(B, V, 2, vec![0.5; B * V * 2], vec![1.0 / 3.0; B * V]).expect("valid");
    let input = || GazeInput::new(tokens.clone(), context.clone());

    let mut group = c.benchmark_group("gaze_step");
    group.sample_size(20);
    group.bench_function("forward", |b| {
        b.iter(|| {
            let out = head.forward(input()).expect("shapes");
            black_box(out.g_hat.sum().into_scalar::<f32>())
        })
    });
    group.bench_function("forward_loss", |b| {
        b.iter(|| {
            let out = head.forward(input()).expect("shapes");
            let l = loss
                .forward(GazeLossInput::new(out.logits, &sampled, &targets).expect("shapes"))
                .expect("loss");
            black_box(l.loss.into_scalar::<f32>())
        })
    });
    group.bench_function("forward_loss_backward", |b| {
        b.iter(|| {
            let out = head.forward(input()).expect("shapes");
            let l = loss
                .forward(GazeLossInput::new(out.logits, &sampled, &targets).expect("shapes"))
                .expect("loss");
            black_box(l.loss.backward())
        })
    });
    group.finish();
}

criterion_group!(benches, step);
criterion_main!(benches);
