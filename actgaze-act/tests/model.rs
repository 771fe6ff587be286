//! Hand-computed checks of the pieces (position embedding, attention, norms) and the shapes of
//! a small randomly initialized ACT.

use std::path::Path;

use actgaze_act::nn::{FrozenBatchNorm2d, LayerNorm, Linear, MultiheadAttention};
use actgaze_act::transformer::sinusoidal_2d;
use actgaze_act::weights::{check_keys, expected_keys};
use actgaze_act::{ActConfig, ActError, ActPolicy};
use burn::tensor::{Device, Tensor, TensorData};

fn t<const D: usize>(v: Vec<f32>, shape: [usize; D]) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), &Device::flex())
}

fn values<const D: usize>(x: Tensor<D>) -> Vec<f32> {
    x.into_data().try_into_vec::<f32>().expect("f32")
}

fn close(a: &[f32], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((f64::from(*x) - y).abs() <= tol, "[{i}] {x} vs {y}");
    }
}

/// A small config: dim 32, 2 heads, 1 encoder and 1 decoder layer, two 64x64 cameras.
pub fn small_config() -> ActConfig {
    let text = r#"{
        "type": "act",
        "input_features": {
            "observation.images.top": {"type": "VISUAL", "shape": [3, 64, 64]},
            "observation.state": {"type": "STATE", "shape": [3]},
            "observation.images.side": {"type": "VISUAL", "shape": [3, 64, 96]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [4]}},
        "chunk_size": 5, "n_action_steps": 5,
        "vision_backbone": "resnet18", "pre_norm": false,
        "dim_model": 32, "n_heads": 2, "dim_feedforward": 48,
        "feedforward_activation": "relu", "n_encoder_layers": 1, "n_decoder_layers": 1,
        "use_vae": true, "latent_dim": 8, "n_vae_encoder_layers": 1,
        "temporal_ensemble_coeff": null
    }"#;
    ActConfig::from_json(text, Path::new("small.json")).expect("valid")
}

#[test]
fn sinusoidal_embedding_by_hand() {
    // dim_model 8: D = 4 per axis, inverse frequencies 10000^(0/4), 10000^(0/4), 10000^(2/4),
    // 10000^(2/4) = 1, 1, 100, 100; a 1 x 2 map.
    let pe = sinusoidal_2d(8, 1, 2);
    let tau = 2.0 * std::f64::consts::PI;
    let y = 1.0 / (1.0 + 1e-6) * tau; // the only row
    let xs = [1.0 / (2.0 + 1e-6) * tau, 2.0 / (2.0 + 1e-6) * tau];
    let wave = |v: f64, i: usize| {
        let f = [1.0, 1.0, 100.0, 100.0][i];
        if i.is_multiple_of(2) {
            (v / f).sin()
        } else {
            (v / f).cos()
        }
    };
    let mut want = Vec::new();
    for i in 0..4 {
        want.extend([wave(y, i), wave(y, i)]); // y half: same for both columns
    }
    for i in 0..4 {
        want.extend([wave(xs[0], i), wave(xs[1], i)]);
    }
    close(&pe, &want, 1e-5);
    // Spot values: cos(pi) = -1 at channel 5 (x half, i = 1), column 0.
    assert!((pe[5 * 2] + 1.0).abs() < 1e-5);
}

fn identity_attention(d: usize, heads: usize) -> MultiheadAttention {
    let mut w = vec![0f32; 3 * d * d];
    for p in 0..3 {
        for i in 0..d {
            w[(p * d + i) * d + i] = 1.0;
        }
    }
    let mut eye = vec![0f32; d * d];
    for i in 0..d {
        eye[i * d + i] = 1.0;
    }
    MultiheadAttention {
        in_proj_weight: t(w, [3 * d, d]),
        in_proj_bias: t(vec![0.0; 3 * d], [3 * d]),
        out_proj: Linear {
            weight: t(eye, [d, d]),
            bias: t(vec![0.0; d], [d]),
        },
        n_heads: heads,
    }
}

#[test]
fn attention_by_hand() {
    let q = t(vec![1.0, 0.0], [1, 1, 2]);
    let k = t(vec![1.0, 0.0, 0.0, 1.0], [1, 2, 2]);
    let v = t(vec![1.0, 2.0, 3.0, 4.0], [1, 2, 2]);
    // One head of 2: scores (1, 0) / sqrt(2).
    let out = values(identity_attention(2, 1).forward(q.clone(), k.clone(), v.clone()));
    let e = (1.0f64 / 2f64.sqrt()).exp();
    let p = e / (e + 1.0);
    close(
        &out,
        &[p + 3.0 * (1.0 - p), 2.0 * p + 4.0 * (1.0 - p)],
        1e-6,
    );
    // Two heads of 1: head 0 sees scores (1, 0), head 1 scores (0, 0) (uniform).
    let out = values(identity_attention(2, 2).forward(q, k, v));
    let p = 1f64.exp() / (1f64.exp() + 1.0);
    close(&out, &[p + 3.0 * (1.0 - p), 3.0], 1e-6);
}

#[test]
fn norms_by_hand() {
    let bn = FrozenBatchNorm2d {
        buffers: [
            t(vec![2.0], [1]),
            t(vec![1.0], [1]),
            t(vec![1.0], [1]),
            t(vec![3.0], [1]),
        ],
    };
    let out = values(bn.forward(t(vec![3.0, -1.0], [1, 1, 1, 2])));
    let s = 2.0 / (3.0f64 + 1e-5).sqrt();
    close(&out, &[2.0 * s + 1.0, -2.0 * s + 1.0], 1e-6);
    let ln = LayerNorm {
        weight: t(vec![1.0, 2.0], [2]),
        bias: t(vec![0.0, 0.5], [2]),
    };
    // (1, 3): mean 2, biased variance 1.
    let out = values(ln.forward(t(vec![1.0, 3.0], [1, 1, 2])));
    let z = 1.0 / (1.0f64 + 1e-5).sqrt();
    close(&out, &[-z, 2.0 * z + 0.5], 1e-6);
}

#[test]
fn small_act_shapes() {
    let config = small_config();
    let policy = ActPolicy::random(config, 7, &Device::flex()).expect("builds");
    let b = 2;
    let images = vec![
        t(vec![0.5; b * 3 * 64 * 64], [b, 3, 64, 64]),
        t(vec![0.25; b * 3 * 64 * 96], [b, 3, 64, 96]),
    ];
    let state = t(vec![0.1, 0.2, 0.3, -0.1, -0.2, -0.3], [b, 3]);
    let trace = policy
        .forward_normalized(&images, Some(state.clone()), None)
        .expect("runs");
    assert_eq!(trace.backbone[0].dims(), [b, 512, 2, 2]);
    assert_eq!(trace.backbone[1].dims(), [b, 512, 2, 3]);
    // latent + state + 4 + 6 image tokens.
    assert_eq!(trace.encoder_in_tokens.dims(), [b, 12, 32]);
    assert_eq!(trace.encoder_in_pos_embed.dims(), [12, 32]);
    assert_eq!(trace.decoder_out.dims(), [b, 5, 32]);
    let chunk = policy
        .predict_action_chunk(&images, Some(state), None)
        .expect("runs");
    assert_eq!(chunk.dims(), [b, 5, 4]);
    assert!(values(chunk).iter().all(|v| v.is_finite()));
    // A missing state is an input error, not a panic.
    assert!(matches!(
        policy.predict_action_chunk(&images, None, None),
        Err(ActError::Input(_))
    ));
}

#[test]
fn a_missing_or_misshapen_key_is_named() {
    let config = small_config();
    let policy = ActPolicy::random(config.clone(), 1, &Device::flex()).expect("builds");
    let mut dict = policy.model.state_dict();
    assert_eq!(dict.len(), expected_keys(&config).len());
    check_keys(&dict, &config, Path::new("m.safetensors")).expect("complete");
    dict.remove("model.decoder.norm.bias");
    let bad = dict.get_mut("model.action_head.weight").expect("present");
    bad.shape = vec![4, 16, 2];
    let e = check_keys(&dict, &config, Path::new("m.safetensors"))
        .expect_err("refused")
        .to_string();
    assert!(e.starts_with("m.safetensors: "), "{e}");
    assert!(e.contains("model.decoder.norm.bias"), "{e}");
    assert!(e.contains("model.action_head.weight: [4, 16, 2]"), "{e}");
}

#[test]
fn pre_norm_gelu_env_state_and_no_vae_build_and_run() {
    let text = r#"{
        "type": "act",
        "input_features": {
            "observation.environment_state": {"type": "ENV", "shape": [6]},
            "observation.images.cam": {"type": "VISUAL", "shape": [3, 32, 32]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [2]}},
        "chunk_size": 3, "n_action_steps": 1,
        "vision_backbone": "resnet18", "pre_norm": true,
        "dim_model": 16, "n_heads": 4, "dim_feedforward": 24,
        "feedforward_activation": "gelu", "n_encoder_layers": 2, "n_decoder_layers": 2,
        "use_vae": false, "latent_dim": 4, "n_vae_encoder_layers": 1
    }"#;
    let config = ActConfig::from_json(text, Path::new("c.json")).expect("valid");
    let keys: Vec<String> = expected_keys(&config).into_iter().map(|(k, _)| k).collect();
    let has = |k: &str| keys.iter().any(|x| x == k);
    assert!(
        has("model.encoder.norm.weight"),
        "pre-norm has the encoder's final norm"
    );
    assert!(has("model.encoder_env_state_input_proj.weight"));
    assert!(has("model.decoder.layers.1.norm3.bias"));
    assert!(!has("model.encoder_robot_state_input_proj.weight"));
    assert!(
        !keys.iter().any(|k| k.starts_with("model.vae_encoder")),
        "no VAE without use_vae"
    );
    let policy = ActPolicy::random(config, 3, &Device::flex()).expect("builds");
    let images = vec![t(vec![0.3; 3 * 32 * 32], [1, 3, 32, 32])];
    let env = t(vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [1, 6]);
    let trace = policy
        .forward_normalized(&images, None, Some(env))
        .expect("runs");
    // latent + env + 1 image token (32 / 32 = 1).
    assert_eq!(trace.encoder_in_tokens.dims(), [1, 3, 16]);
    assert_eq!(trace.actions.dims(), [1, 3, 2]);
    assert!(values(trace.actions).iter().all(|v| v.is_finite()));
}
