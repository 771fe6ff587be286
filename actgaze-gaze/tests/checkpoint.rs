//! Save/load of the gaze head: identical logits after a round trip, and clear errors naming the
//! file for truncated, corrupt or mismatched checkpoints.

use std::collections::BTreeMap;
use std::path::PathBuf;

use actgaze_gaze::{
    GazeError, GazeHeadConfig, GazeInput, load_gaze_head, read_gaze_meta, save_gaze_head,
};
use burn::tensor::{Device, Distribution, Tensor};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("actgaze-gaze-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn config() -> GazeHeadConfig {
    GazeHeadConfig::new(8, 4, 2)
        .with_hidden(16)
        .with_hidden_layers(3)
        .with_zero_init_output(false)
}

#[test]
fn round_trip_gives_identical_logits_and_keeps_the_config_and_extra_fields() {
    let device = Device::flex();
    let head = config().init(&device).expect("valid");
    let d = dir("roundtrip");
    let (weights, meta) = (d.join("gaze.safetensors"), d.join("gaze.json"));
    let mut extra = BTreeMap::new();
    extra.insert("step".to_string(), serde_json::json!(42));
    save_gaze_head(&head, &weights, &meta, extra.clone()).expect("saves");
    let (loaded, record) = load_gaze_head(&weights, &meta, &device).expect("loads");
    assert_eq!(loaded.config(), head.config());
    assert_eq!(record.extra, extra);
    let tokens = Tensor::<3>::random([2, 512, 8], Distribution::Normal(0.0, 1.0), &device);
    let context = Tensor::<2>::random([2, 4], Distribution::Normal(0.0, 1.0), &device);
    let logits = |h: &actgaze_gaze::GazeHead| -> Vec<f32> {
        let out = h
            .forward(GazeInput::new(tokens.clone(), context.clone()))
            .expect("shapes");
        out.logits.try_into_vec_as::<f32>().expect("f32")
    };
    let (a, b) = (logits(&head), logits(&loaded));
    assert_eq!(a, b);
    // A fresh head differs (the test can fail).
    assert_ne!(a, logits(&config().init(&device).expect("valid")));
    // No temporary files are left behind.
    assert_eq!(std::fs::read_dir(&d).expect("list").count(), 2);
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn truncated_corrupt_and_mismatched_files_are_rejected_naming_the_file() {
    let device = Device::flex();
    let head = config().init(&device).expect("valid");
    let d = dir("broken");
    let (weights, meta) = (d.join("gaze.safetensors"), d.join("gaze.json"));
    save_gaze_head(&head, &weights, &meta, BTreeMap::new()).expect("saves");
    let bytes = std::fs::read(&weights).expect("read");

    std::fs::write(&weights, &bytes[..bytes.len() / 2]).expect("truncate");
    let err = load_gaze_head(&weights, &meta, &device).expect_err("truncated");
    assert!(
        matches!(&err, GazeError::Checkpoint { path, .. } if path == &weights),
        "{err}"
    );
    assert!(
        err.to_string().contains("gaze.safetensors") && err.to_string().contains("truncated"),
        "{err}"
    );

    let mut corrupt = bytes.clone();
    let last = corrupt.len() - 1;
    corrupt[last] ^= 0xff;
    std::fs::write(&weights, &corrupt).expect("corrupt");
    let err = load_gaze_head(&weights, &meta, &device).expect_err("corrupt");
    assert!(err.to_string().contains("corrupt"), "{err}");

    std::fs::write(&weights, &bytes).expect("restore");
    let text = std::fs::read_to_string(&meta).expect("read meta");
    std::fs::write(&meta, &text[..text.len() / 2]).expect("truncate meta");
    let err = read_gaze_meta(&meta).expect_err("truncated JSON");
    assert!(
        matches!(&err, GazeError::Checkpoint { path, .. } if path == &meta),
        "{err}"
    );

    // Weights of another architecture under this JSON.
    let other = GazeHeadConfig::new(8, 4, 2)
        .with_hidden(16)
        .with_hidden_layers(1)
        .init(&device)
        .expect("valid");
    let (w2, m2) = (d.join("other.safetensors"), d.join("other.json"));
    save_gaze_head(&other, &w2, &m2, BTreeMap::new()).expect("saves");
    std::fs::write(&meta, &text).expect("restore meta");
    let mut record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&m2).expect("read")).expect("json");
    record["config"] =
        serde_json::from_str::<serde_json::Value>(&text).expect("json")["config"].clone();
    std::fs::write(&m2, record.to_string()).expect("write");
    let err = load_gaze_head(&w2, &m2, &device).expect_err("mismatch");
    assert!(
        matches!(&err, GazeError::Checkpoint { path, .. } if path == &w2),
        "{err}"
    );

    let err = load_gaze_head(&d.join("missing.safetensors"), &meta, &device).expect_err("missing");
    assert!(err.to_string().contains("missing.safetensors"), "{err}");
    std::fs::remove_dir_all(&d).ok();
}
