//! Counterfactual relevance of a small random ACT: distributions that sum to 1, zero responses
//! where an intervention changes nothing, and responses equal to a direct recomputation of one
//! variant.

use std::path::Path;

use actgaze_act::explain::{
    BLOCKS, CameraIntervention, Estimator, ExplainOptions, Frame, explain_frame,
    upsample_to_patches,
};
use actgaze_act::policy::l1_chunk_loss;
use actgaze_act::{ActConfig, ActError, ActPolicy};
use actgaze_core::MultiViewImage;
use burn::tensor::{Device, Tensor, TensorData};

fn config(side_b: usize) -> ActConfig {
    let text = format!(
        r#"{{
        "type": "act",
        "input_features": {{
            "observation.images.top": {{"type": "VISUAL", "shape": [3, 64, 64]}},
            "observation.state": {{"type": "STATE", "shape": [3]}},
            "observation.images.side": {{"type": "VISUAL", "shape": [3, {side_b}, {side_b}]}}
        }},
        "output_features": {{"action": {{"type": "ACTION", "shape": [4]}}}},
        "chunk_size": 5, "n_action_steps": 5,
        "vision_backbone": "resnet18", "pre_norm": false,
        "dim_model": 32, "n_heads": 2, "dim_feedforward": 48,
        "feedforward_activation": "relu", "n_encoder_layers": 1, "n_decoder_layers": 1,
        "use_vae": true, "latent_dim": 8, "n_vae_encoder_layers": 1,
        "temporal_ensemble_coeff": null
    }}"#
    );
    ActConfig::from_json(&text, Path::new("small.json")).expect("valid")
}

fn textured(side: usize, phase: f32) -> Vec<f32> {
    (0..3 * side * side)
        .map(|i| 0.5 + 0.45 * (i as f32 * 0.61 + phase).sin())
        .collect()
}

fn frame(side_b: usize) -> Frame {
    Frame {
        images: vec![textured(64, 0.0), textured(side_b, 1.3)],
        state: Some(vec![0.1, -0.2, 0.3]),
        target: Some((0..20).map(|i| i as f32 * 0.05 - 0.4).collect()),
        is_pad: Some(vec![false, false, false, false, true]),
        ..Frame::default()
    }
}

fn sum(v: &[f32]) -> f32 {
    v.iter().sum()
}

fn chunk(
    policy: &ActPolicy,
    images: &[Vec<f32>],
    sides: [usize; 2],
    zero: Option<usize>,
) -> Tensor<3> {
    let device = Device::flex();
    let imgs: Vec<Tensor<4>> = images
        .iter()
        .zip(sides)
        .map(|(v, s)| Tensor::from_data(TensorData::new(v.clone(), [1, 3, s, s]), &device))
        .collect();
    let state = Tensor::from_data(TensorData::new(vec![0.1f32, -0.2, 0.3], [1, 3]), &device);
    let (mut imgs, state, _) = policy
        .normalize_inputs(&imgs, Some(state), None)
        .expect("fits");
    if let Some(c) = zero {
        imgs[c] = imgs[c].clone().zeros_like();
    }
    policy
        .forward_normalized(&imgs, state, None)
        .expect("runs")
        .actions
}

fn sq_change(a: Tensor<3>, b: Tensor<3>) -> f32 {
    (a - b).powi_scalar(2).sum().into_scalar()
}

#[test]
fn distributions_sum_to_one_and_responses_match_a_direct_recomputation() {
    let policy = ActPolicy::random(config(48), 3, &Device::flex()).expect("builds");
    let f = frame(48);
    let out = explain_frame(&policy, &f, &ExplainOptions::default()).expect("explains");
    assert_eq!(out.w.len(), 2);
    assert!((sum(&out.w) - 1.0).abs() < 1e-5);
    for q in &out.q {
        assert_eq!(q.len(), BLOCKS * BLOCKS);
        assert!((sum(q) - 1.0).abs() < 1e-5);
    }
    let total: f32 = out.relevance.iter().map(|m| sum(m)).sum();
    assert!((total - 1.0).abs() < 1e-5, "maps sum to {total}");
    let att: f32 = out.attention.iter().map(|a| sum(a)).sum();
    assert!((att - 1.0).abs() < 1e-5);
    assert_eq!(out.feature_grids, vec![[2, 2], [2, 2]]);
    // Block 5 (row 1, column 1) of the 48-pixel camera: pixels 12..24, sigma 3 pixels.
    let clean = chunk(&policy, &f.images, [64, 48], None);
    let mut side = MultiViewImage::from_vec(1, 48, f.images[1].clone()).expect("48");
    side.blur_region(0, (12, 12, 24, 24), 3.0).expect("inside");
    let blurred = vec![f.images[0].clone(), side.into_vec()];
    let want = sq_change(chunk(&policy, &blurred, [64, 48], None), clean.clone());
    let got = out.block_responses[1][5];
    assert!(want > 0.0);
    assert!((got - want).abs() <= 1e-4 * want + 1e-9, "{got} vs {want}");
    // Camera 0 zeroed in normalized space.
    let want = sq_change(chunk(&policy, &f.images, [64, 48], Some(0)), clean.clone());
    let got = out.camera_responses[0];
    assert!((got - want).abs() <= 1e-4 * want + 1e-9, "{got} vs {want}");
    // The loss difference of the same block, by hand.
    let opts = ExplainOptions {
        estimator: Estimator::LossDifference,
        ..ExplainOptions::default()
    };
    let out = explain_frame(&policy, &f, &opts).expect("explains");
    let target = Tensor::from_data(
        TensorData::new(f.target.clone().expect("set"), [1, 5, 4]),
        &Device::flex(),
    );
    let pad = Tensor::from_data(
        TensorData::new(f.is_pad.clone().expect("set"), [1, 5]),
        &Device::flex(),
    );
    let loss = |a: Tensor<3>| -> f32 {
        l1_chunk_loss(a, target.clone(), Some(pad.clone()))
            .expect("fits")
            .into_scalar()
    };
    let want = loss(chunk(&policy, &blurred, [64, 48], None)) - loss(clean);
    let got = out.block_responses[1][5];
    assert!(
        (got - want).abs() <= 1e-4 * want.abs() + 1e-6,
        "{got} vs {want}"
    );
}

#[test]
fn blurring_a_uniform_image_changes_nothing() {
    let policy = ActPolicy::random(config(64), 9, &Device::flex()).expect("builds");
    let f = Frame {
        images: vec![vec![0.3; 3 * 64 * 64], vec![0.7; 3 * 64 * 64]],
        state: Some(vec![0.1, -0.2, 0.3]),
        ..Frame::default()
    };
    let out = explain_frame(&policy, &f, &ExplainOptions::default()).expect("explains");
    for (c, (r, q)) in out.block_responses.iter().zip(&out.q).enumerate() {
        assert!(r.iter().all(|v| v.abs() < 1e-8), "camera {c}: {r:?}");
        assert!(
            q.iter().all(|v| (v - 1.0 / 16.0).abs() < 1e-7),
            "camera {c}: {q:?}"
        );
    }
    // Removing a camera does change the chunk.
    assert!(out.camera_responses.iter().all(|v| *v > 0.0));
    // And blurring a uniform camera whole changes nothing either: uniform camera weights.
    let opts = ExplainOptions {
        camera: CameraIntervention::Blur,
        ..ExplainOptions::default()
    };
    let out = explain_frame(&policy, &f, &opts).expect("explains");
    assert!(out.camera_responses.iter().all(|v| v.abs() < 1e-8));
    assert_eq!(out.w, vec![0.5, 0.5]);
}

#[test]
fn bad_frames_are_refused() {
    let policy = ActPolicy::random(config(40), 1, &Device::flex()).expect("builds");
    let err = explain_frame(&policy, &frame(40), &ExplainOptions::default());
    assert!(
        matches!(&err, Err(ActError::Input(m)) if m.contains("observation.images.side") && m.contains("multiple of 16")),
        "{err:?}"
    );
    let policy = ActPolicy::random(config(48), 1, &Device::flex()).expect("builds");
    let mut f = frame(48);
    f.target = None;
    let opts = ExplainOptions {
        estimator: Estimator::LossDifference,
        ..ExplainOptions::default()
    };
    assert!(matches!(
        explain_frame(&policy, &f, &opts),
        Err(ActError::Input(_))
    ));
}

#[test]
fn upsampling_repeats_the_feature_cells() {
    let up = upsample_to_patches(&[1.0, 2.0, 3.0, 4.0], [2, 2]);
    assert_eq!(up[0], 1.0);
    assert_eq!(up[7], 1.0);
    assert_eq!(up[8], 2.0);
    assert_eq!(up[8 * 16], 3.0);
    assert_eq!(up[255], 4.0);
}
