//! LeRobot datasets on the command line: `cargo xtask demos --format lerobot` writes one,
//! `cargo xtask train --dataset` trains the smoke preset on it as a foreign dataset (no
//! simulator, no ground truth) and reports the held-out validation action loss and heatmaps,
//! and bad input fails with the file and field named.
//!
//! Needs xtask's `lerobot` feature (the system's FFmpeg): `cargo test -p xtask --features lerobot --test lerobot`.
#![cfg(feature = "lerobot")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use actgaze_core::ExperimentConfig;
use actgaze_core::run::read_json;
use actgaze_eval::dataset_report::DatasetReport;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn xtask(args: &[&str], paths: &[(&str, &Path)]) -> (Output, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_xtask"));
    cmd.current_dir(root()).args(args);
    for (flag, path) in paths {
        cmd.arg(flag).arg(path);
    }
    let output = cmd.output().expect("xtask runs");
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output, text)
}

#[test]
fn a_foreign_lerobot_dataset_trains_and_reports_validation_loss_and_heatmaps() {
    let dir = std::env::temp_dir().join(format!("actgaze-xtask-lerobot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let cfg = ExperimentConfig::load(&root().join("configs/smoke.toml")).expect("smoke preset");
    let config = dir.join("smoke.toml");
    std::fs::write(&config, cfg.to_toml_string()).expect("config");
    let data = dir.join("demos");
    let (out, text) = xtask(
        &[
            "demos",
            "--format",
            "lerobot",
            "--task",
            "straw",
            "--episodes",
            "4",
        ],
        &[("--config", &config), ("--out", &data)],
    );
    assert!(out.status.success(), "demos failed:\n{text}");
    assert!(data.join("meta/info.json").is_file());

    // Without its `actgaze` block the dataset reads as anyone's: no boxes, no simulator.
    let info = data.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).expect("info")).expect("json");
    v.as_object_mut().expect("object").remove("actgaze");
    std::fs::write(&info, v.to_string()).expect("info");

    let run = dir.join("run");
    let (out, text) = xtask(
        &["train", "--backend", "cpu"],
        &[("--config", &config), ("--dataset", &data), ("--out", &run)],
    );
    assert!(out.status.success(), "train failed:\n{text}");
    assert!(text.contains("ground-truth boxes: no"), "{text}");
    let report: DatasetReport = read_json(&run.join("report-dataset.json")).expect("report");
    for name in ["stage1", "base", "stage3"] {
        let loss = report.val_loss.get(name).copied().unwrap_or(f64::NAN);
        assert!(loss.is_finite() && loss > 0.0, "{name}: {loss}");
    }
    assert!(report.s_gt.starts_with("unavailable"));
    assert!(!report.heatmaps.is_empty());
    for h in &report.heatmaps {
        assert!(run.join(h).is_file(), "{h}");
    }
    assert!(
        !run.join("report.json").exists(),
        "no simulator report on foreign data"
    );
    let saved = ExperimentConfig::load(&run.join("config.toml")).expect("config");
    assert_eq!(saved.data.source.as_deref(), Some(data.as_path()));

    // A camera key the dataset does not have: refused, naming info.json and the key.
    let (out, text) = xtask(
        &[
            "train",
            "--backend",
            "cpu",
            "--camera",
            "head=observation.images.cam_high",
        ],
        &[
            ("--config", &config),
            ("--dataset", &data),
            ("--out", &dir.join("run2")),
        ],
    );
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains("info.json") && text.contains("observation.images.cam_high"),
        "{text}"
    );
    assert!(
        !dir.join("run2").exists(),
        "a dataset that fails to read leaves no run behind"
    );
    std::fs::remove_dir_all(&dir).ok();
}
