//! The policy overfits a tiny synthetic dataset with AdamW: the loss falls at least tenfold.

mod common;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use common::*;

#[test]
fn overfits_a_tiny_dataset() {
    let device = Device::flex().autodiff();
    device.seed(0);
    let mut net = config(0).init(&device).expect("valid config");
    let frames = Frames::random(4, 21);
    let obs = frames.observation(&device);
    // Targets are a fixed function of the state, so they are learnable from the observation; the
    // flow draw (t, noise) is fixed per sample, so the network can memorize the velocities.
    let actions: Vec<f32> = frames
        .states
        .iter()
        .flat_map(|s| (0..CHUNK).flat_map(move |h| [s[0] + 0.1 * h as f32, s[1] - s[2]]))
        .collect();
    let mut f = flow(4, 22, &device);
    f.actions = Tensor::from_data(TensorData::new(actions, [4, CHUNK, ACTION]), &device);
    let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
    let mut losses = Vec::new();
    for _ in 0..150 {
        let loss = net.loss(&obs, &f).expect("loss").mean();
        losses.push(to_vec(loss.clone())[0]);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(3e-3, net, grads);
    }
    let first = losses[0];
    let last = losses[losses.len() - 5..].iter().sum::<f32>() / 5.0;
    eprintln!(
        "overfit: loss {first:.4} -> {last:.5} ({:.0}x)",
        first / last
    );
    assert!(first.is_finite() && last.is_finite());
    assert!(
        last * 10.0 < first,
        "loss fell from {first} to {last} only: {losses:?}"
    );
}
