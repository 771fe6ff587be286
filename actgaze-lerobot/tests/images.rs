//! Camera features of dtype `image` (each frame's PNG in the data files, what LeRobot writes
//! with `use_videos=False`): written by our writer with `image_features`, they read back frame
//! for frame (PNG is lossless), resize like video frames, and a wrong camera key is refused
//! listing every camera feature of either kind. Needs no FFmpeg.

use actgaze_lerobot::table::Table;
use actgaze_lerobot::{LeRobotError, WriteConfig, read_dataset};
use actgaze_sim::CAMERA_NAMES;
use arrow_array::Array;

mod common;

fn image_cfg() -> WriteConfig {
    WriteConfig {
        image_features: true,
        ..WriteConfig::default()
    }
}

#[test]
fn image_features_read_back_frame_for_frame() {
    let sim = common::short_sim();
    let data = common::straw(2, 5, &sim);
    let dir = common::write_with(&data, "images-roundtrip", &image_cfg());
    assert!(!dir.join("videos").exists(), "no video files");
    let info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("meta/info.json")).expect("info.json"),
    )
    .expect("json");
    assert!(info["video_path"].is_null());
    for cam in CAMERA_NAMES {
        let key = actgaze_lerobot::camera_key(cam);
        assert_eq!(info["features"][&key]["dtype"], "image", "{key}");
    }
    // LeRobot's layout: a struct column of the PNG bytes and a path.
    let rows = Table::read(&dir.join("data/chunk-000/file-000.parquet")).expect("reads");
    let front = rows
        .image_bytes(&actgaze_lerobot::camera_key(CAMERA_NAMES[0]))
        .expect("image column");
    assert_eq!(front.len(), data.frames());
    assert!(front.iter().all(|png| png.starts_with(b"\x89PNG")));

    let back = read_dataset(&dir, &common::read_cfg(&sim)).expect("reads");
    assert!(back.from_simulator && back.has_gt_boxes);
    let side = sim.image_side as u32;
    assert_eq!(back.source_sizes, [(side, side); 3]);
    assert_eq!(back.dataset.episodes.len(), data.episodes.len());
    for (a, b) in data.episodes.iter().zip(&back.dataset.episodes) {
        assert_eq!(a.states, b.states);
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.object_boxes, b.object_boxes);
        assert!(
            a.images == b.images,
            "a PNG frame differs from the written one"
        );
    }

    // Read at half the side: resized as a video frame would be, the boxes scaled with it.
    let mut half = common::read_cfg(&sim);
    half.image_side = sim.image_side / 2;
    let small = read_dataset(&dir, &half).expect("reads at half the side");
    let e = &small.dataset.episodes[0];
    assert_eq!(e.images.len(), data.episodes[0].images.len() / 4);
    let (a, b) = (&data.episodes[0].object_boxes[0], &e.object_boxes[0]);
    for (va, vb) in a.iter().zip(b) {
        for (ba, bb) in va.iter().zip(vb) {
            if let (Some(ba), Some(bb)) = (ba, bb) {
                assert!((ba.x0 / 2.0 - bb.x0).abs() < 1e-4, "{ba:?} {bb:?}");
                assert!((ba.y1 / 2.0 - bb.y1).abs() < 1e-4, "{ba:?} {bb:?}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_wrong_camera_key_lists_every_camera_feature_of_either_kind() {
    let sim = common::short_sim();
    let data = common::straw(2, 5, &sim);
    let dir = common::write_with(&data, "images-camera", &image_cfg());
    // One camera declared a video feature instead: the list names both kinds.
    let head = actgaze_lerobot::camera_key(CAMERA_NAMES[0]);
    common::edit_info(&dir, |info| {
        info["features"][&head]["dtype"] = "video".into();
    });
    let mut cfg = common::read_cfg(&sim);
    cfg.cameras[1] = "observation.images.front".into();
    let err = read_dataset(&dir, &cfg).expect_err("no such camera");
    let text = err.to_string();
    assert!(
        matches!(&err, LeRobotError::Camera { key, available, .. }
            if key == "observation.images.front" && available.len() == 3),
        "{text}"
    );
    assert!(text.contains(&format!("{head} (video)")), "{text}");
    for cam in &CAMERA_NAMES[1..] {
        let key = actgaze_lerobot::camera_key(cam);
        assert!(text.contains(&format!("{key} (image)")), "{text}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_image_that_does_not_decode_is_refused_naming_the_file_feature_and_row() {
    let sim = common::short_sim();
    let data = common::straw(2, 5, &sim);
    let key = actgaze_lerobot::camera_key(CAMERA_NAMES[2]);
    let file = "data/chunk-000/file-000.parquet";
    let dir = common::write_with(&data, "images-corrupt", &image_cfg());
    common::rewrite(&dir.join(file), |name, a| {
        (name == key).then(|| {
            let n = a.len();
            let mut rows = vec![b"\x89PNG but not really".to_vec(); n];
            rows[0] = b"garbage".to_vec();
            actgaze_lerobot::table::image_column(rows)
        })
    });
    let err = read_dataset(&dir, &common::read_cfg(&sim)).expect_err("corrupt image");
    let text = err.to_string();
    assert!(
        text.contains("file-000.parquet") && text.contains(&key) && text.contains("row 0"),
        "{text}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
