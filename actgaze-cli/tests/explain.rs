//! `actgaze explain` end to end: a tiny LeRobot dataset with PNG image features written by
//! `actgaze demos`, a small random ACT saved in LeRobot's layout, the sheets and explain.json;
//! and bad input refused without an explain.json.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use actgaze_act::{ActConfig, ActPolicy};

fn actgaze(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_actgaze"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run actgaze")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-explain-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// A small random ACT over `cameras` (64x64), state 5, action 5, chunk 4, saved to `dir/policy`.
fn policy(dir: &Path, cameras: &[&str]) -> PathBuf {
    save_policy(dir, cameras, 64, "policy")
}

/// The same with one camera of `side` pixels, saved to `dir/policy-<side>`.
fn policy_of_side(dir: &Path, camera: &str, side: usize) -> PathBuf {
    save_policy(dir, &[camera], side, &format!("policy-{side}"))
}

fn save_policy(dir: &Path, cameras: &[&str], side: usize, name: &str) -> PathBuf {
    let cams: Vec<String> = cameras
        .iter()
        .map(|c| format!(r#""{c}": {{"type": "VISUAL", "shape": [3, {side}, {side}]}},"#))
        .collect();
    let text = format!(
        r#"{{
        "type": "act",
        "input_features": {{
            {}
            "observation.state": {{"type": "STATE", "shape": [5]}}
        }},
        "output_features": {{"action": {{"type": "ACTION", "shape": [5]}}}},
        "chunk_size": 4, "n_action_steps": 4,
        "vision_backbone": "resnet18", "pre_norm": false,
        "dim_model": 32, "n_heads": 2, "dim_feedforward": 48,
        "feedforward_activation": "relu", "n_encoder_layers": 1, "n_decoder_layers": 1,
        "use_vae": true, "latent_dim": 8, "n_vae_encoder_layers": 1,
        "temporal_ensemble_coeff": null
    }}"#,
        cams.concat()
    );
    let config = ActConfig::from_json(&text, Path::new("small.json")).expect("valid");
    let policy = ActPolicy::random(config, 4, &burn::tensor::Device::flex()).expect("builds");
    let out = dir.join(name);
    policy.save(&out).expect("saves");
    out
}

fn dataset(dir: &Path) -> PathBuf {
    let out = actgaze(
        &[
            "demos",
            "--task",
            "straw",
            "--format",
            "lerobot",
            "--image-features",
            "--episodes",
            "1",
            "--out",
            "ds",
        ],
        dir,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir.join("ds")
}

fn sum(v: &serde_json::Value) -> f64 {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .sum()
}

#[test]
fn explain_writes_sheets_and_every_number() {
    let dir = temp_dir("ok");
    let ds = dataset(&dir);
    let pol = policy(
        &dir,
        &["observation.images.head", "observation.images.wrist_left"],
    );
    let args = [
        "explain",
        "--policy",
        pol.to_str().expect("utf-8"),
        "--dataset",
        ds.to_str().expect("utf-8"),
        "--frames",
        "3",
        "--estimator",
        "loss-difference",
        "--out",
        "out",
    ];
    let out = actgaze(&args, &dir);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("frames/s"), "{stdout}");
    let text = std::fs::read_to_string(dir.join("out/explain.json")).expect("explain.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("json");
    assert_eq!(json["estimator"], "loss_difference");
    let frames = json["frames"].as_array().expect("frames");
    // 34 frames, 3 spread evenly.
    let indices: Vec<u64> = frames
        .iter()
        .map(|f| f["index"].as_u64().expect("index"))
        .collect();
    assert_eq!(indices, vec![0, 16, 33]);
    for f in frames {
        assert_eq!(f["w"].as_array().expect("w").len(), 2);
        assert!((sum(&f["w"]) - 1.0).abs() < 1e-5);
        for q in f["q"].as_array().expect("q") {
            assert_eq!(q.as_array().expect("q_c").len(), 16);
            assert!((sum(q) - 1.0).abs() < 1e-5);
        }
        let att: f64 = f["attention"]
            .as_array()
            .expect("att")
            .iter()
            .map(sum)
            .sum();
        assert!((att - 1.0).abs() < 1e-5);
        assert_eq!(f["block_responses"].as_array().expect("blocks").len(), 2);
        assert!(
            f["s_gt_relevance"].as_f64().is_some(),
            "our exports carry boxes"
        );
        let name = format!("frame-{:05}", f["index"].as_u64().expect("index"));
        for ext in ["png", "svg"] {
            assert!(
                dir.join(format!("out/{name}.{ext}")).exists(),
                "{name}.{ext}"
            );
        }
    }
    assert!(json["forward_frames_per_second"].as_f64().expect("fps") > 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_refused_without_an_explain_json() {
    let dir = temp_dir("bad");
    let ds = dataset(&dir);
    let pol = policy(&dir, &["observation.images.top"]);
    let run = |frames: &str| {
        actgaze(
            &[
                "explain",
                "--policy",
                pol.to_str().expect("utf-8"),
                "--dataset",
                ds.to_str().expect("utf-8"),
                "--frames",
                frames,
                "--out",
                "out",
            ],
            &dir,
        )
    };
    let out = run("2");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("observation.images.top"), "{stderr}");
    let out = run("0");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("--frames"), "{stderr}");
    assert!(!dir.join("out/explain.json").exists());
    // A camera side that is not a multiple of 16 is refused, naming the feature.
    let pol = policy_of_side(&dir, "observation.images.head", 40);
    let out = actgaze(
        &[
            "explain",
            "--policy",
            pol.to_str().expect("utf-8"),
            "--dataset",
            ds.to_str().expect("utf-8"),
            "--out",
            "out",
        ],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("observation.images.head") && stderr.contains("multiple of 16"),
        "{stderr}"
    );
    assert!(!dir.join("out/explain.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
