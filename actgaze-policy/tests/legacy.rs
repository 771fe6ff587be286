//! With `vision.stem = "linear"` and `policy.state_to_actions = false` the network is the one of
//! before the two options: the same parameters and, from the same seed, the same numbers.
//! A file of its own: seeding the device races with other tests that initialize networks.

mod common;

use actgaze_core::config::VisionStem;
use burn::tensor::Device;
use common::*;

#[test]
fn with_both_options_off_a_seeded_network_computes_what_it_did_before_them() {
    // Per-sample losses of this network, recorded at commit 4d6cb39 (before the options). burn
    // initializes parameters lazily, at their first use, so a change of the order in which the
    // forward pass reads them changes these numbers too.
    let before = [1.546_024_2_f32, 2.574_251_7];
    let device = Device::flex();
    device.seed(3);
    let mut cfg = config(0);
    cfg.vision.stem = VisionStem::Linear;
    cfg.policy.state_to_actions = false;
    let net = cfg.init(&device).expect("valid config");
    // Its parameter count at the same commit.
    assert_eq!(burn::module::Module::num_params(&net), 13_746);
    let obs = Frames::random(2, 1).observation(&device);
    let loss = to_vec(
        net.loss(&obs, &flow(2, 2, &device))
            .expect("loss")
            .per_sample,
    );
    assert_eq!(loss.len(), 2);
    for (got, want) in loss.iter().zip(before) {
        assert!((got - want).abs() < 1e-4 * want, "{got} vs {want}");
    }
}
