//! Frames that are not square: `pad` (openpi's `resize_with_pad`, the default) keeps the aspect
//! ratio and pads with black, `stretch` fills the side; the boxes of our own exports move with
//! their frames; and a square export reads the same in both modes, at its own side and at
//! another.
//!
//! Needs the `video` feature (the system's FFmpeg): `cargo test -p actgaze-lerobot --features video`.
#![cfg(feature = "video")]

use std::path::Path;
use std::sync::Arc;

use actgaze_core::config::ResizeMode;
use actgaze_core::{NormKind, PixelBox, TaskName};
use actgaze_lerobot::table::{f32_rows, i64_rows};
use actgaze_lerobot::video::encode;
use actgaze_lerobot::{LeRobotData, ReadConfig, VideoConfig, read_dataset};
use actgaze_sim::observation::{MAX_BOXES, VIEWS};
use actgaze_sim::{CAMERA_NAMES, Dataset};

mod common;

use common::{edit_info, rewrite};

use common::short_sim as sim;

fn dataset() -> Dataset {
    common::straw(2, 13, &sim())
}

fn read(dir: &Path, side: usize, resize: ResizeMode) -> LeRobotData {
    let mut cfg = common::read_cfg(&sim());
    cfg.image_side = side;
    cfg.resize = resize;
    read_dataset(dir, &cfg).expect("reads")
}

fn scaled(b: &PixelBox, k: f32) -> PixelBox {
    PixelBox {
        x0: b.x0 * k,
        y0: b.y0 * k,
        x1: b.x1 * k,
        y1: b.y1 * k,
    }
}

#[test]
fn a_square_export_reads_the_same_padded_or_stretched_with_its_boxes_scaled_alike() {
    let data = dataset();
    let dir = common::write_to(&data, "square");
    assert_eq!(
        ReadConfig::actgaze(&sim(), TaskName::Straw, NormKind::ZScore).resize,
        ResizeMode::Pad
    );
    for side in [64, 128] {
        let pad = read(&dir, side, ResizeMode::Pad);
        let stretch = read(&dir, side, ResizeMode::Stretch);
        assert_eq!(pad.source_sizes, [(64, 64); VIEWS]);
        assert!(
            pad == stretch,
            "{side} px: the same frames and boxes in both modes"
        );
        let k = side as f32 / 64.0;
        let b = &pad.dataset;
        assert_eq!(b.image_side(), side);
        for (ea, eb) in data.episodes.iter().zip(&b.episodes) {
            assert_eq!(eb.images.len(), ea.len() * VIEWS * 3 * side * side);
            let want: Vec<[Vec<PixelBox>; VIEWS]> = ea
                .gt_boxes
                .iter()
                .map(|f| {
                    f.clone()
                        .map(|v| v.iter().take(MAX_BOXES).map(|b| scaled(b, k)).collect())
                })
                .collect();
            assert_eq!(eb.gt_boxes, want, "{side} px");
            let want: Vec<_> = ea
                .object_boxes
                .iter()
                .map(|f| f.map(|v| v.map(|b| b.map(|b| scaled(&b, k)))))
                .collect();
            assert_eq!(eb.object_boxes, want, "{side} px");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

const SOURCE: (usize, usize) = (128, 96);
const GREEN: [u8; 3] = [20, 200, 20];
const BLUE: [u8; 3] = [20, 20, 200];

/// The export with every camera's video replaced by `frames` 128x96 frames, green above the
/// middle and blue below, and every view's first ground-truth box set to the centre half of
/// the 128x96 frame, `[32, 24, 96, 72]`.
fn non_square(data: &Dataset, name: &str) -> std::path::PathBuf {
    let dir = common::write_to(data, name);
    let (w, h) = SOURCE;
    let frame: Vec<u8> = (0..h)
        .flat_map(|y| (0..w).flat_map(move |_| if y < h / 2 { GREEN } else { BLUE }))
        .collect();
    let frames = vec![frame.as_slice(); data.frames()];
    for cam in CAMERA_NAMES {
        let key = actgaze_lerobot::camera_key(cam);
        let path = dir.join(format!("videos/{key}/chunk-000/file-000.mp4"));
        std::fs::remove_file(&path).expect("the export's video");
        encode(&path, &frames, w, h, 10, &VideoConfig::default()).expect("encodes");
        edit_info(&dir, |v| {
            v["features"][&key]["shape"] = serde_json::json!([h, w, 3]);
            v["features"][&key]["info"]["video.height"] = h.into();
            v["features"][&key]["info"]["video.width"] = w.into();
        });
    }
    let n = data.frames();
    rewrite(&dir.join("data/chunk-000/file-000.parquet"), |name, _| {
        match name {
            "actgaze.gt_box_count" => Some(i64_rows(vec![1; n * VIEWS], VIEWS)),
            "actgaze.gt_boxes" => {
                let mut slot = [-1.0f32; MAX_BOXES * 4];
                slot[..4].copy_from_slice(&[32.0, 24.0, 96.0, 72.0]);
                Some(f32_rows(slot.repeat(n * VIEWS), VIEWS * MAX_BOXES * 4))
            }
            _ => None,
        }
        .map(|a| a as Arc<dyn arrow_array::Array>)
    });
    dir
}

/// The pixel (r, g, b) at row `y`, column `x` of view `v` of frame `t`.
fn pixel(d: &Dataset, e: usize, t: usize, v: usize, y: usize, x: usize) -> [u8; 3] {
    let side = d.image_side();
    let f = d.episodes[e].frame_bytes(t, side);
    let plane = side * side;
    std::array::from_fn(|c| f[(v * 3 + c) * plane + y * side + x])
}

fn near(a: [u8; 3], b: [u8; 3]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.abs_diff(y) <= 12)
}

#[test]
fn a_non_square_camera_is_padded_with_black_or_stretched_and_its_boxes_move_with_it() {
    let data = dataset();
    let dir = non_square(&data, "non-square");
    let pad = read(&dir, 64, ResizeMode::Pad);
    let stretch = read(&dir, 64, ResizeMode::Stretch);
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(pad.source_sizes, [(128, 96); VIEWS]);
    // 128x96 at 64 px: 64x48 at rows 8..56, black above and below.
    let (p, s) = (&pad.dataset, &stretch.dataset);
    for e in 0..p.episodes.len() {
        for t in [0, p.episodes[e].len() - 1] {
            for v in 0..VIEWS {
                for x in [0, 31, 63] {
                    for y in (0..8).chain(56..64) {
                        assert_eq!(pixel(p, e, t, v, y, x), [0; 3], "pad row {y} is black");
                    }
                    for (y, want) in [(9, GREEN), (28, GREEN), (36, BLUE), (54, BLUE)] {
                        let got = pixel(p, e, t, v, y, x);
                        assert!(
                            near(got, want),
                            "pad row {y} col {x}: {got:?}, want {want:?}"
                        );
                    }
                    for (y, want) in [(0, GREEN), (28, GREEN), (36, BLUE), (63, BLUE)] {
                        let got = pixel(s, e, t, v, y, x);
                        assert!(
                            near(got, want),
                            "stretch row {y} col {x}: {got:?}, want {want:?}"
                        );
                    }
                }
            }
        }
    }
    // The box [32, 24, 96, 72] of the 128x96 frame: halved and moved down 8 rows when padded,
    // halved across and scaled by 2/3 down when stretched.
    let b = |x0, y0, x1, y1| vec![PixelBox { x0, y0, x1, y1 }];
    for (read, want) in [
        (p, b(16.0, 20.0, 48.0, 44.0)),
        (s, b(16.0, 16.0, 48.0, 48.0)),
    ] {
        for ep in &read.episodes {
            for frame in &ep.gt_boxes {
                for view in frame {
                    assert_eq!(*view, want);
                }
            }
        }
    }
}
