//! Counterfactual interventions over three-view frames at 64 and 224 px: frames per second for
//! the camera mask and for the region blur (2x2-patch block, sigma = one patch side).
//!
//! `cargo bench -p actgaze-core --bench interventions`

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use actgaze_core::{CandidateSet, Intervention, MaskFill, MultiViewImage};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

fn textured(views: usize, side: usize) -> MultiViewImage {
    let data = (0..views * 3 * side * side)
        .map(|i| ((i * 2654435761) % 1000) as f32 / 1000.0)
        .collect();
    MultiViewImage::from_vec(views, side, data).expect("valid shape")
}

fn interventions(c: &mut Criterion) {
    let candidates = CandidateSet::new(2, 2).expect("valid");
    let mut group = c.benchmark_group("interventions");
    group.throughput(Throughput::Elements(1)); // one three-view frame per iteration
    for side in [64usize, 224] {
        let frame = textured(3, side);
        let patch = side / 16;
        group.bench_with_input(BenchmarkId::new("mask_view", side), &frame, |b, frame| {
            b.iter(|| {
                let mut f = frame.clone();
                f.apply(&Intervention::MaskView {
                    view: 1,
                    fill: MaskFill::Zero,
                })
                .expect("view 1");
                black_box(f)
            })
        });
        group.bench_with_input(BenchmarkId::new("blur_region", side), &frame, |b, frame| {
            let mut k = 0;
            b.iter(|| {
                let mut f = frame.clone();
                let candidate = candidates.as_slice()[k % candidates.len()];
                k += 7;
                f.apply(&Intervention::BlurRegion {
                    view: 2,
                    candidate,
                    sigma: patch as f32,
                })
                .expect("inside");
                black_box(f)
            })
        });
        group.bench_with_input(BenchmarkId::new("clone_only", side), &frame, |b, frame| {
            b.iter(|| black_box(frame.clone()))
        });
    }
    group.finish();
}

criterion_group!(benches, interventions);
criterion_main!(benches);
