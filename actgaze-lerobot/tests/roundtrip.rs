//! A dataset written from the simulator reads back exactly (states, actions, indices,
//! instruction, boxes) and its frames within the AV1 codec's loss; each kind of bad input is
//! refused with an error naming the file and the field.
//!
//! Needs the `video` feature (the system's FFmpeg): `cargo test -p actgaze-lerobot --features video`.
#![cfg(feature = "video")]

use std::path::{Path, PathBuf};

use actgaze_core::config::SimConfig;
use actgaze_lerobot::table::Table;
use actgaze_lerobot::{LeRobotError, ReadConfig, WriteConfig, read_dataset, write_dataset};
use actgaze_sim::observation::VIEWS;
use actgaze_sim::{CAMERA_NAMES, Dataset};

/// The codec-loss bounds of the round trip at 64 px, AV1 crf 20, yuv420p, in 0..255 per
/// channel (R, G, B), measured on this test's dataset: mean absolute error 2.26, 0.70, 2.53,
/// 99th percentile 21, 9, 26, maximum 97, 51, 83;
/// the bounds leave some margin. The maximum is large because 4:2:0 chroma is sampled once
/// per 2x2 pixels, which blurs the colour across the one-pixel edges of small objects; the
/// bulk of the pixels is within a few levels.
const MEAN_BOUND: f64 = 3.0;
const P99_BOUND: u8 = 32;
const MAX_BOUND: u8 = 128;

mod common;

use common::{edit_info, rewrite};

fn sim() -> SimConfig {
    common::sim(60)
}

fn dataset() -> Dataset {
    common::straw(2, 3, &sim())
}

fn read_cfg() -> ReadConfig {
    common::read_cfg(&sim())
}

/// Writes a small dataset once per test into its own directory.
fn written(name: &str) -> (Dataset, PathBuf) {
    let data = dataset();
    let dir = common::write_to(&data, name);
    (data, dir)
}

/// Per channel: the mean absolute error, the 99th percentile and the largest error, in 0..255,
/// over every pixel of every frame of every view.
struct FrameErrors {
    mean: [f64; 3],
    p99: [u8; 3],
    max: [u8; 3],
}

fn frame_errors(a: &Dataset, b: &Dataset) -> FrameErrors {
    let side = a.image_side();
    let plane = side * side;
    let mut hist = [[0u64; 256]; 3];
    for (ea, eb) in a.episodes.iter().zip(&b.episodes) {
        for (fa, fb) in ea.images.chunks(3 * plane).zip(eb.images.chunks(3 * plane)) {
            for (c, h) in hist.iter_mut().enumerate() {
                for p in 0..plane {
                    h[fa[c * plane + p].abs_diff(fb[c * plane + p]) as usize] += 1;
                }
            }
        }
    }
    let n: u64 = hist[0].iter().sum();
    let mean = hist.map(|h| {
        h.iter()
            .enumerate()
            .map(|(d, k)| d as f64 * *k as f64)
            .sum::<f64>()
            / n as f64
    });
    let pct = |h: &[u64; 256], q: f64| -> u8 {
        let mut acc = 0;
        for (d, k) in h.iter().enumerate() {
            acc += k;
            if acc as f64 >= q * n as f64 {
                return d as u8;
            }
        }
        255
    };
    FrameErrors {
        mean,
        p99: std::array::from_fn(|c| pct(&hist[c], 0.99)),
        max: std::array::from_fn(|c| pct(&hist[c], 1.0)),
    }
}

#[test]
fn a_written_dataset_reads_back_exactly_and_its_frames_within_the_codec_loss() {
    let (data, dir) = written("roundtrip");
    let back = read_dataset(&dir, &read_cfg()).expect("reads");
    let b = &back.dataset;
    assert!(back.has_gt_boxes && back.from_simulator);
    assert_eq!(b.task, data.task);
    assert_eq!(b.instruction, data.instruction);
    assert_eq!(b.seed, data.seed);
    assert_eq!(b.sim, data.sim);
    assert_eq!(b.norm_stats, data.norm_stats);
    assert_eq!(b.episodes.len(), data.episodes.len());
    for (ea, eb) in data.episodes.iter().zip(&b.episodes) {
        assert_eq!(ea.seed, eb.seed);
        assert_eq!(ea.success, eb.success);
        assert_eq!(ea.states, eb.states);
        assert_eq!(ea.actions, eb.actions);
        assert_eq!(ea.phases, eb.phases);
        let clipped: Vec<_> = ea
            .gt_boxes
            .iter()
            .map(|f| {
                f.clone().map(|v| {
                    v.into_iter()
                        .take(actgaze_sim::observation::MAX_BOXES)
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        assert_eq!(clipped, eb.gt_boxes);
        assert_eq!(ea.object_boxes, eb.object_boxes);
        assert_eq!(ea.images.len(), eb.images.len());
    }
    // The indices as written: global index, frame index and episode index per row.
    let rows = Table::read(&dir.join("data/chunk-000/file-000.parquet")).expect("reads");
    let n = data.frames();
    assert_eq!(
        rows.i64s("index").expect("index"),
        (0..n as i64).collect::<Vec<_>>()
    );
    let mut frame_index = Vec::new();
    let mut episode_index = Vec::new();
    for (e, ep) in data.episodes.iter().enumerate() {
        frame_index.extend(0..ep.len() as i64);
        episode_index.extend(std::iter::repeat_n(e as i64, ep.len()));
    }
    assert_eq!(rows.i64s("frame_index").expect("frame_index"), frame_index);
    assert_eq!(
        rows.i64s("episode_index").expect("episode_index"),
        episode_index
    );
    assert_eq!(rows.i64s("task_index").expect("task_index"), vec![0; n]);

    let e = frame_errors(&data, b);
    eprintln!(
        "round trip at 64 px, per channel R, G, B: mean abs error {:.3?}, p99 {:?}, max {:?}",
        e.mean, e.p99, e.max
    );
    for c in 0..3 {
        assert!(
            e.mean[c] <= MEAN_BOUND,
            "channel {c}: mean {} > {MEAN_BOUND}",
            e.mean[c]
        );
        assert!(
            e.p99[c] <= P99_BOUND,
            "channel {c}: p99 {} > {P99_BOUND}",
            e.p99[c]
        );
        assert!(
            e.max[c] <= MAX_BOUND,
            "channel {c}: max {} > {MAX_BOUND}",
            e.max[c]
        );
    }
    // Frames are where they belong: each decoded frame is closer to its own source frame than
    // to the next one of the same episode (so no off-by-one in the timestamps).
    let side = data.image_side();
    let plane = VIEWS * 3 * side * side;
    let ep = &data.episodes[1];
    let got = &b.episodes[1];
    let dist = |x: &[u8], y: &[u8]| {
        x.iter()
            .zip(y)
            .map(|(a, b)| a.abs_diff(*b) as u64)
            .sum::<u64>()
    };
    for t in 0..ep.len() - 1 {
        let own = dist(
            &got.images[t * plane..(t + 1) * plane],
            &ep.images[t * plane..(t + 1) * plane],
        );
        let next = dist(
            &got.images[t * plane..(t + 1) * plane],
            &ep.images[(t + 1) * plane..(t + 2) * plane],
        );
        assert!(
            own <= next,
            "frame {t}: {own} to its source, {next} to the next"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn writing_over_an_existing_directory_is_refused() {
    let (data, dir) = written("exists");
    let err = write_dataset(&data, &dir, &WriteConfig::default()).expect_err("exists");
    assert!(matches!(err, LeRobotError::InvalidArgument { .. }), "{err}");
    // The good dataset is untouched.
    read_dataset(&dir, &read_cfg()).expect("still reads");
    std::fs::remove_dir_all(&dir).ok();
}

/// One dataset for the error tests; each test breaks its own copy.
fn broken(name: &str, breaker: impl FnOnce(&Path)) -> LeRobotError {
    common::refused(&dataset(), name, &read_cfg(), breaker)
}

#[test]
fn bad_input_gets_errors_naming_file_and_field() {
    // A missing info.json key.
    let err = broken("missing-key", |d| {
        edit_info(d, |v| {
            v.as_object_mut().expect("object").remove("fps");
        })
    });
    assert!(
        matches!(&err, LeRobotError::MissingKey { key, .. } if key == "fps"),
        "{err}"
    );
    assert!(err.to_string().contains("info.json"), "{err}");

    // Another codebase_version, refused with the version named.
    let err = broken("version", |d| {
        edit_info(d, |v| v["codebase_version"] = "v2.1".into())
    });
    assert!(
        matches!(&err, LeRobotError::Version { found, .. } if found == "v2.1"),
        "{err}"
    );
    assert!(err.to_string().contains("v2.1"), "{err}");

    // A camera key not in features.
    let (_, dir) = written("camera");
    let mut cfg = read_cfg();
    cfg.cameras[0] = "observation.images.cam_high".into();
    let err = read_dataset(&dir, &cfg).expect_err("no such camera");
    std::fs::remove_dir_all(&dir).ok();
    assert!(
        matches!(&err, LeRobotError::Camera { key, view, .. } if key == "observation.images.cam_high" && view == CAMERA_NAMES[0]),
        "{err}"
    );

    // A parquet column of the wrong type: the state stored as int64.
    let err = broken("column-type", |d| {
        rewrite_data(d, |name, col| {
            (name == "observation.state")
                .then(|| actgaze_lerobot::table::i64_rows(vec![0; col.len() * 5], 5))
        })
    });
    assert!(
        matches!(&err, LeRobotError::Field { field, path, .. } if field == "observation.state" && path.ends_with("file-000.parquet")),
        "{err}"
    );

    // A parquet column of the wrong length: the action with 4 values per row.
    let err = broken("column-length", |d| {
        rewrite_data(d, |name, col| {
            (name == "action")
                .then(|| actgaze_lerobot::table::f32_rows(vec![0.0; col.len() * 4], 4))
        })
    });
    assert!(
        matches!(&err, LeRobotError::Field { field, reason, .. } if field == "action" && reason.contains("4 values")),
        "{err}"
    );

    // An unreadable video.
    let err = broken("video", |d| {
        std::fs::write(
            d.join("videos/observation.images.wrist_left/chunk-000/file-000.mp4"),
            b"not a video",
        )
        .expect("writes")
    });
    assert!(
        matches!(&err, LeRobotError::Video { path, .. } if path.to_string_lossy().contains("observation.images.wrist_left")),
        "{err}"
    );

    // A timestamp outside its video: the second episode's frames said to start 100 s in.
    let err = broken("timestamp", |d| {
        let path = d.join("meta/episodes/chunk-000/file-000.parquet");
        rewrite(&path, |name, col| {
            (name == "videos/observation.images.head/from_timestamp").then(|| {
                let v: Vec<f64> = (0..col.len()).map(|i| i as f64 * 100.0).collect();
                std::sync::Arc::new(arrow_array::Float64Array::from(v)) as arrow_array::ArrayRef
            })
        })
    });
    assert!(
        matches!(&err, LeRobotError::Timestamp { episode: 1, frame: 0, path, .. } if path.to_string_lossy().contains("observation.images.head")),
        "{err}"
    );
}

/// Rewrites the data file, replacing the columns `f` returns a new array for.
fn rewrite_data(
    dir: &Path,
    f: impl Fn(&str, &arrow_array::ArrayRef) -> Option<arrow_array::ArrayRef>,
) {
    rewrite(&dir.join("data/chunk-000/file-000.parquet"), f)
}
