//! A LeRobot dataset whose cameras are image features (PNG bytes in the data files, LeRobot's
//! `use_videos=False`), as anyone's: `demos --format lerobot --image-features` writes it with no
//! FFmpeg, and with its `actgaze` block removed (no boxes, no simulator) `train --dataset` runs
//! the smoke preset on it end to end in the default build, which has no video codec at all.

use std::path::Path;
use std::process::Output;

use actgaze_core::run::read_json;
use actgaze_eval::dataset_report::DatasetReport;

mod common;

fn xtask(args: &[&str]) -> (Output, String) {
    common::output(common::xtask().args(args))
}

#[test]
fn a_lerobot_dataset_of_image_features_trains_the_smoke_preset() {
    let dir = common::scratch("image-dataset");
    let config = common::write_config(&dir, &common::smoke());
    let config = config.to_str().expect("utf-8 path");
    let data = dir.join("demos");
    let data = data.to_str().expect("utf-8 path");

    let (out, text) = xtask(&[
        "demos",
        "--format",
        "lerobot",
        "--image-features",
        "--task",
        "straw",
        "--episodes",
        "4",
        "--config",
        config,
        "--out",
        data,
    ]);
    assert!(out.status.success(), "demos failed:\n{text}");
    assert!(text.contains("cameras as PNG image features"), "{text}");
    let info_path = Path::new(data).join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).expect("info")).expect("json");
    for view in ["head", "wrist_left", "wrist_right"] {
        let key = format!("observation.images.{view}");
        assert_eq!(info["features"][&key]["dtype"], "image", "{key}");
    }
    assert!(!Path::new(data).join("videos").exists(), "no videos");
    // Without its `actgaze` block the dataset reads as anyone's: no boxes, no simulator.
    info.as_object_mut().expect("object").remove("actgaze");
    std::fs::write(&info_path, info.to_string()).expect("info");

    let run = dir.join("run");
    let (out, text) = xtask(&[
        "train",
        "--backend",
        "cpu",
        "--config",
        config,
        "--dataset",
        data,
        "--out",
        run.to_str().expect("utf-8 path"),
    ]);
    assert!(out.status.success(), "train failed:\n{text}");
    assert!(text.contains("ground-truth boxes: no"), "{text}");
    let report: DatasetReport = read_json(&run.join("report-dataset.json")).expect("report");
    for name in ["stage1", "base", "stage3"] {
        let loss = report.val_loss.get(name).copied().unwrap_or(f64::NAN);
        assert!(loss.is_finite() && loss > 0.0, "{name}: {loss}");
    }
    assert!(!report.heatmaps.is_empty());
    for h in &report.heatmaps {
        assert!(run.join(h).is_file(), "{h}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
