//! A small randomly initialized ACT written in LeRobot's layout and read back: the same keys,
//! shapes and bits, the same normalizers, and identical chunks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use actgaze_act::config::{Feature, FeatureType, Features};
use actgaze_act::normalize::Normalizer;
use actgaze_act::weights::{RawTensor, StateDict, expected_keys, read_safetensors};
use actgaze_act::{ActConfig, ActPolicy};
use burn::tensor::{Device, Tensor, TensorData};

fn small_config() -> ActConfig {
    let text = r#"{
        "type": "act",
        "input_features": {
            "observation.images.wrist": {"type": "VISUAL", "shape": [3, 64, 64]},
            "observation.images.front": {"type": "VISUAL", "shape": [3, 64, 64]},
            "observation.state": {"type": "STATE", "shape": [3]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [4]}},
        "chunk_size": 6, "n_action_steps": 6,
        "normalization_mapping": {"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ACTION": "MEAN_STD"},
        "vision_backbone": "resnet18", "pre_norm": false,
        "dim_model": 32, "n_heads": 2, "dim_feedforward": 64,
        "feedforward_activation": "relu", "n_encoder_layers": 1, "n_decoder_layers": 1,
        "use_vae": true, "latent_dim": 8, "n_vae_encoder_layers": 1,
        "temporal_ensemble_coeff": null
    }"#;
    ActConfig::from_json(text, Path::new("small.json")).expect("valid")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-act-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn raw(data: Vec<f32>, shape: Vec<usize>) -> RawTensor {
    RawTensor { shape, data }
}

fn normalizer(config: &ActConfig, with_inputs: bool) -> Normalizer {
    let mut features = Vec::new();
    let mut stats = StateDict::new();
    if with_inputs {
        for (name, _) in config.cameras() {
            features.push((
                name.clone(),
                Feature {
                    kind: FeatureType::Visual,
                    shape: vec![3, 64, 64],
                },
            ));
            stats.insert(
                format!("{name}.mean"),
                raw(vec![0.485, 0.456, 0.406], vec![3, 1, 1]),
            );
            stats.insert(
                format!("{name}.std"),
                raw(vec![0.229, 0.224, 0.225], vec![3, 1, 1]),
            );
        }
        features.push((
            "observation.state".into(),
            Feature {
                kind: FeatureType::State,
                shape: vec![3],
            },
        ));
        stats.insert(
            "observation.state.min".into(),
            raw(vec![-1.0, 0.0, 2.0], vec![3]),
        );
        stats.insert(
            "observation.state.max".into(),
            raw(vec![1.0, 0.5, 2.0], vec![3]),
        );
    }
    features.push((
        "action".into(),
        Feature {
            kind: FeatureType::Action,
            shape: vec![4],
        },
    ));
    stats.insert(
        "action.mean".into(),
        raw(vec![0.1, -0.2, 0.3, 0.0], vec![4]),
    );
    stats.insert("action.std".into(), raw(vec![2.0, 0.5, 1.0, 0.0], vec![4]));
    Normalizer {
        eps: 1e-8,
        features: Features(features),
        norm_map: config.normalization_mapping.clone(),
        stats,
    }
}

fn bits(dict: &StateDict) -> BTreeMap<String, (Vec<usize>, Vec<u32>)> {
    dict.iter()
        .map(|(k, t)| {
            (
                k.clone(),
                (
                    t.shape.clone(),
                    t.data.iter().map(|v| v.to_bits()).collect(),
                ),
            )
        })
        .collect()
}

fn inputs(device: &Device) -> (Vec<Tensor<4>>, Tensor<2>) {
    let b = 2;
    let n = b * 3 * 64 * 64;
    let img = |phase: f32| {
        let v = (0..n)
            .map(|i| ((i as f32 * 0.37 + phase).sin() + 1.0) / 2.0)
            .collect();
        Tensor::<4>::from_data(TensorData::new(v, [b, 3, 64, 64]), device)
    };
    let state = Tensor::from_data(
        TensorData::new(vec![0.5, 0.1, 2.0, -0.5, 0.4, 2.0], [b, 3]),
        device,
    );
    (vec![img(0.0), img(1.3)], state)
}

fn chunk_bits(t: Tensor<3>) -> Vec<u32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("f32")
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn a_small_act_round_trips_bit_for_bit() {
    let device = Device::flex();
    let config = small_config();
    let mut policy = ActPolicy::random(config.clone(), 42, &device).expect("builds");
    policy.normalizer = Some(normalizer(&config, true));
    policy.unnormalizer = Some(normalizer(&config, false));
    let dir = temp_dir("roundtrip");
    policy.save(&dir).expect("saves");

    // The file holds LeRobot's keys and shapes (F32 is the only dtype read_safetensors accepts).
    let written = read_safetensors(&dir.join("model.safetensors")).expect("reads");
    let keys: Vec<(String, Vec<usize>)> = written
        .iter()
        .map(|(k, t)| (k.clone(), t.shape.clone()))
        .collect();
    let mut expected = expected_keys(&config);
    expected.sort();
    assert_eq!(keys, expected);
    assert_eq!(bits(&written), bits(&policy.model.state_dict()));

    let back = ActPolicy::load(&dir, &device).expect("loads");
    assert_eq!(back.config, policy.config);
    assert_eq!(
        back.config.cameras(),
        policy.config.cameras(),
        "camera order kept"
    );
    assert_eq!(back.normalizer, policy.normalizer);
    assert_eq!(back.unnormalizer, policy.unnormalizer);
    assert_eq!(
        bits(&back.model.state_dict()),
        bits(&policy.model.state_dict())
    );

    let (images, state) = inputs(&device);
    let a = policy
        .predict_action_chunk(&images, Some(state.clone()), None)
        .expect("runs");
    let b = back
        .predict_action_chunk(&images, Some(state), None)
        .expect("runs");
    assert_eq!(a.dims(), [2, 6, 4]);
    let (a, b) = (chunk_bits(a), chunk_bits(b));
    assert_eq!(a, b, "identical chunks after reload");
    // Action 3 has std 0: unnormalized it is the mean, 0, whatever the network says.
    assert!(
        a.iter()
            .skip(3)
            .step_by(4)
            .all(|&v| f32::from_bits(v) == 0.0)
    );

    // Saving the reloaded policy gives the same bytes.
    let again = temp_dir("roundtrip-again");
    back.save(&again).expect("saves");
    for f in [
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    ] {
        let x = std::fs::read(dir.join(f)).expect("first");
        let y = std::fs::read(again.join(f)).expect("second");
        assert!(x == y, "{f} differs between saves");
    }
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&again);
}

#[test]
fn other_seeds_give_other_chunks() {
    // The round trip above would pass for a network that ignored its weights; this one would not.
    let device = Device::flex();
    let config = small_config();
    let a = ActPolicy::random(config.clone(), 1, &device).expect("builds");
    let b = ActPolicy::random(config, 2, &device).expect("builds");
    let (images, state) = inputs(&device);
    let ca = a
        .predict_action_chunk(&images, Some(state.clone()), None)
        .expect("runs");
    let cb = b
        .predict_action_chunk(&images, Some(state), None)
        .expect("runs");
    assert_ne!(chunk_bits(ca), chunk_bits(cb));
}
