//! Checkpoints: save then load gives identical outputs; truncated or corrupt files are rejected
//! with an error naming the file.

mod common;

use std::path::PathBuf;

use actgaze_policy::{
    CheckpointContents, PolicyError, load_checkpoint, read_meta, save_checkpoint,
};
use burn::tensor::Device;
use common::*;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-policy-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn contents(prefix_layers: usize) -> CheckpointContents {
    let mut extra = std::collections::BTreeMap::new();
    extra.insert("step".to_string(), serde_json::json!(7));
    CheckpointContents {
        config: config(prefix_layers),
        tokenizer: tokenizer(),
        norm: fitted_norm(3.0),
        extra,
    }
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let device = Device::flex();
    let dir = temp_dir("roundtrip");
    let (weights, meta) = (dir.join("stage1.safetensors"), dir.join("stage1.json"));
    let net = config(1).init(&device).expect("valid config");
    save_checkpoint(&net, &contents(1), &weights, &meta).expect("saves");
    let (loaded, record) = load_checkpoint(&weights, &meta, &device).expect("loads");
    assert_eq!(record.config, config(1));
    assert_eq!(record.tokenizer, tokenizer());
    assert_eq!(record.norm, fitted_norm(3.0));
    assert_eq!(record.extra["step"], serde_json::json!(7));
    let obs = Frames::random(2, 30).observation(&device);
    let f = flow(2, 31, &device);
    let (a, b) = (
        net.loss(&obs, &f).expect("loss"),
        loaded.loss(&obs, &f).expect("loss"),
    );
    assert_eq!(to_vec(a.per_sample), to_vec(b.per_sample));
    assert_eq!(to_vec(a.alpha), to_vec(b.alpha));
    let (sa, sb) = (
        net.sample(&obs, f.noise.clone()).expect("sample"),
        loaded.sample(&obs, f.noise).expect("sample"),
    );
    assert_eq!(to_vec(sa.actions), to_vec(sb.actions));
    // A differently initialized network really differs (the comparison above can fail).
    let other = config(1).init(&device).expect("valid config");
    let c = other.loss(&obs, &flow(2, 31, &device)).expect("loss");
    assert_ne!(
        to_vec(c.per_sample),
        to_vec(
            net.loss(&obs, &flow(2, 31, &device))
                .expect("loss")
                .per_sample
        )
    );
    // Both files were written atomically: no temporaries left behind.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .expect("list")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncated_or_corrupt_checkpoints_are_rejected_naming_the_file() {
    let device = Device::flex();
    let dir = temp_dir("corrupt");
    let (weights, meta) = (dir.join("stage1.safetensors"), dir.join("stage1.json"));
    let net = config(0).init(&device).expect("valid config");
    save_checkpoint(&net, &contents(0), &weights, &meta).expect("saves");
    let good = std::fs::read(&weights).expect("read");

    std::fs::write(&weights, &good[..good.len() / 2]).expect("truncate");
    let err = load_checkpoint(&weights, &meta, &device).expect_err("truncated");
    assert!(
        matches!(err, PolicyError::Checkpoint { ref path, .. } if path == &weights),
        "{err}"
    );
    assert!(
        err.to_string().contains("stage1.safetensors") && err.to_string().contains("truncated"),
        "{err}"
    );

    let mut flipped = good.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 0x40;
    std::fs::write(&weights, &flipped).expect("corrupt");
    let err = load_checkpoint(&weights, &meta, &device).expect_err("corrupt");
    assert!(
        err.to_string().contains("stage1.safetensors") && err.to_string().contains("corrupt"),
        "{err}"
    );

    std::fs::write(&weights, &good).expect("restore");
    let text = std::fs::read_to_string(&meta).expect("read");
    std::fs::write(&meta, &text[..text.len() / 2]).expect("truncate meta");
    let err = read_meta(&meta).expect_err("truncated JSON");
    assert!(err.to_string().contains("stage1.json"), "{err}");

    // Weights that are internally valid but belong to another architecture.
    let other = config(1).init(&device).expect("valid config");
    save_checkpoint(&other, &contents(1), &weights, &meta).expect("saves");
    let mut record = read_meta(&meta).expect("valid");
    record.config = config(0);
    std::fs::write(&meta, serde_json::to_string(&record).expect("ser")).expect("write");
    let err = load_checkpoint(&weights, &meta, &device).expect_err("mismatched architecture");
    assert!(
        err.to_string().contains("stage1.safetensors") && err.to_string().contains("unused"),
        "{err}"
    );

    let err =
        load_checkpoint(&dir.join("missing.safetensors"), &meta, &device).expect_err("missing");
    assert!(err.to_string().contains("missing.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_weights_are_plain_safetensors() {
    let device = Device::flex();
    let dir = temp_dir("plain");
    let (weights, meta) = (dir.join("w.safetensors"), dir.join("w.json"));
    let net = config(0).init(&device).expect("valid config");
    save_checkpoint(&net, &contents(0), &weights, &meta).expect("saves");
    let bytes = std::fs::read(&weights).expect("read");
    // safetensors: an 8-byte little-endian header length, then a JSON header.
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("JSON header");
    let names: Vec<&String> = header.as_object().expect("object").keys().collect();
    assert!(names.iter().any(|k| k.contains("expert")), "{names:?}");
    assert!(names.iter().any(|k| k.contains("vit")), "{names:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_checkpoint_loaded_on_an_autodiff_device_keeps_training() {
    let device = Device::flex().autodiff();
    let dir = temp_dir("autodiff");
    let (weights, meta) = (dir.join("s.safetensors"), dir.join("s.json"));
    let net = config(0).init(&device).expect("valid config");
    save_checkpoint(&net, &contents(0), &weights, &meta).expect("saves from an autodiff model");
    let (loaded, _) = load_checkpoint(&weights, &meta, &device).expect("loads");
    let obs = Frames::random(2, 32).observation(&device);
    let loss = loaded
        .loss(&obs, &flow(2, 33, &device))
        .expect("loss")
        .mean();
    let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &loaded);
    let params = burn::module::Module::num_params(&loaded);
    assert!(
        !grads.is_empty(),
        "loaded parameters must be trainable ({params} parameters)"
    );
    // Every parameter tensor receives a gradient.
    let before = burn::optim::GradientsParams::from_grads(
        net.loss(&obs, &flow(2, 33, &device))
            .expect("loss")
            .mean()
            .backward(),
        &net,
    );
    assert_eq!(grads.len(), before.len());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_config_written_before_the_stem_and_state_fields_still_reads() {
    use actgaze_core::config::VisionStem;

    let device = Device::flex();
    let dir = temp_dir("old-format");
    let (weights, meta) = (dir.join("stage1.safetensors"), dir.join("stage1.json"));
    // The network of before: linear patch embedding, no state embedding in the expert.
    let mut old = contents(0);
    old.config.vision.stem = VisionStem::Linear;
    old.config.policy.state_to_actions = false;
    let net = old.config.init(&device).expect("valid config");
    save_checkpoint(&net, &old, &weights, &meta).expect("saves");
    // Its JSON as it was written then, without the two fields.
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&meta).expect("read")).expect("JSON");
    let config = &mut json["config"];
    assert_eq!(config["vision"]["stem"], "linear");
    assert_eq!(config["policy"]["state_to_actions"], false);
    config["vision"]
        .as_object_mut()
        .expect("vision")
        .remove("stem");
    config["policy"]
        .as_object_mut()
        .expect("policy")
        .remove("state_to_actions");
    let old_json = serde_json::to_string(&json).expect("ser");
    std::fs::write(&meta, &old_json).expect("write");
    // It parses, with the new defaults.
    let record = read_meta(&meta).expect("an old config still deserializes");
    assert_eq!(record.config.vision.stem, VisionStem::Conv);
    assert!(record.config.policy.state_to_actions);
    // The old weights lack the stem and the state embedding, and the error says what to set.
    let err = load_checkpoint(&weights, &meta, &device).expect_err("old weights, new network");
    let msg = err.to_string();
    assert!(
        msg.contains("prefix.vit.stem.")
            && msg.contains("expert.state_embed.")
            && msg.contains("\"stem\": \"linear\""),
        "{msg}"
    );
    // Setting the two fields as the hint says loads them.
    let fixed = old_json.replacen("\"vision\":{", "\"vision\":{\"stem\":\"linear\",", 1);
    let fixed = fixed.replacen("\"policy\":{", "\"policy\":{\"state_to_actions\":false,", 1);
    std::fs::write(&meta, fixed).expect("write");
    let (loaded, _) = load_checkpoint(&weights, &meta, &device).expect("loads");
    let obs = Frames::random(2, 32).observation(&device);
    let f = flow(2, 33, &device);
    assert_eq!(
        to_vec(net.loss(&obs, &f).expect("loss").per_sample),
        to_vec(loaded.loss(&obs, &f).expect("loss").per_sample)
    );
    std::fs::remove_dir_all(&dir).ok();
}
