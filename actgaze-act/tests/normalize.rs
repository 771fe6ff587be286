//! The normalizer's arithmetic by hand, and a processor file whose statistics are missing.

use std::collections::BTreeMap;

use actgaze_act::ActError;
use actgaze_act::config::{Feature, FeatureType, Features};
use actgaze_act::normalize::{NormMode, Normalizer, Processor};
use actgaze_act::weights::{RawTensor, StateDict};
use burn::tensor::{Device, Tensor, TensorData};

fn raw(data: Vec<f32>) -> RawTensor {
    RawTensor {
        shape: vec![data.len()],
        data,
    }
}

fn normalizer(state_mode: &str) -> Normalizer {
    let mut stats = StateDict::new();
    stats.insert("observation.state.mean".into(), raw(vec![1.0, -2.0]));
    stats.insert("observation.state.std".into(), raw(vec![2.0, 0.0]));
    stats.insert("observation.state.min".into(), raw(vec![-1.0, 3.0]));
    stats.insert("observation.state.max".into(), raw(vec![3.0, 3.0]));
    let norm_map = BTreeMap::from([
        ("STATE".to_string(), state_mode.to_string()),
        ("ACTION".to_string(), "IDENTITY".to_string()),
    ]);
    Normalizer {
        eps: 1e-8,
        features: Features(vec![
            (
                "observation.state".into(),
                Feature {
                    kind: FeatureType::State,
                    shape: vec![2],
                },
            ),
            (
                "action".into(),
                Feature {
                    kind: FeatureType::Action,
                    shape: vec![2],
                },
            ),
        ]),
        norm_map,
        stats,
    }
}

fn run(n: &Normalizer, name: &str, x: [f32; 2], inverse: bool) -> Vec<f32> {
    let t = Tensor::<2>::from_data(TensorData::new(x.to_vec(), [1, 2]), &Device::flex());
    n.apply(name, t, inverse)
        .expect("applies")
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32")
}

#[test]
fn mean_std_min_max_identity_by_hand() {
    let n = normalizer("MEAN_STD");
    assert_eq!(n.mode("observation.state"), Some(NormMode::MeanStd));
    // (5 - 1) / (2 + 1e-8) = 2 in f32; (x + 2) / 1e-8 for the zero std.
    assert_eq!(
        run(&n, "observation.state", [5.0, -2.0], false),
        vec![2.0, 0.0]
    );
    assert_eq!(
        run(&n, "observation.state", [2.0, 7.0], true),
        vec![5.0, -2.0]
    );
    let n = normalizer("MIN_MAX");
    // 2 (1 - -1) / 4 - 1 = 0; a zero range divides by eps: 2 (3 - 3) / 1e-8 - 1 = -1.
    assert_eq!(
        run(&n, "observation.state", [1.0, 3.0], false),
        vec![0.0, -1.0]
    );
    // (x + 1) / 2 * 4 - 1 and (x + 1) / 2 * 1e-8 + 3.
    assert_eq!(
        run(&n, "observation.state", [1.0, -1.0], true),
        vec![3.0, 3.0]
    );
    // IDENTITY, and a feature the step does not list, pass unchanged.
    assert_eq!(run(&n, "action", [0.5, 9.0], false), vec![0.5, 9.0]);
    assert_eq!(
        run(&n, "observation.other", [0.5, 9.0], false),
        vec![0.5, 9.0]
    );
}

#[test]
fn a_missing_statistic_is_named() {
    let dir = std::env::temp_dir().join(format!("actgaze-act-norm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let mut n = normalizer("MEAN_STD");
    n.write_processor(&dir, Processor::Pre).expect("writes");
    let back = Normalizer::from_processor(
        &dir.join("policy_preprocessor.json"),
        "normalizer_processor",
    )
    .expect("reads");
    // Only the statistics the modes use are read back.
    assert_eq!(back.stats.len(), 2);
    assert_eq!(back.features, n.features);
    n.stats.remove("observation.state.std");
    n.write_processor(&dir, Processor::Pre).expect("writes");
    let e = Normalizer::from_processor(
        &dir.join("policy_preprocessor.json"),
        "normalizer_processor",
    )
    .expect_err("refused");
    assert!(matches!(e, ActError::Weights { .. }), "{e}");
    assert!(e.to_string().contains("observation.state.std"), "{e}");
    let e = Normalizer::from_processor(
        &dir.join("policy_preprocessor.json"),
        "unnormalizer_processor",
    )
    .expect_err("no such step");
    assert!(
        matches!(&e, ActError::Config { key, .. } if key == "steps"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
