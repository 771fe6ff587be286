//! A dataset split over several data files, video files and episodes files in two or more
//! `chunk-XXX` directories, each split on its own episode boundaries, reads back like the
//! same dataset in one file of each kind; an episode whose metadata names the wrong file, a
//! missing file and an episode listed twice are refused naming the file.
//!
//! Needs the `video` feature (the system's FFmpeg): `cargo test -p actgaze-lerobot --features video`.
#![cfg(feature = "video")]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use actgaze_lerobot::table::Table;
use actgaze_lerobot::{LeRobotError, WriteConfig, read_dataset, write_dataset};
use actgaze_sim::observation::VIEWS;
use actgaze_sim::{CAMERA_NAMES, Dataset, EpisodeRecord};
use arrow_array::{ArrayRef, Int64Array};

mod common;

use common::rewrite;

use common::{short_read_cfg as read_cfg, short_sim as sim};

/// Seven episodes, every other one of another task.
fn dataset() -> Dataset {
    let mut data = common::straw(7, 17, &sim());
    for e in data.episodes.iter_mut().skip(1).step_by(2) {
        e.instruction = "pick up the cup".into();
    }
    data
}

/// Data files of 3 episodes, video files of 2, episodes files of 3, 2 files a chunk.
fn split_cfg() -> WriteConfig {
    WriteConfig {
        episodes_per_data_file: 3,
        episodes_per_video_file: 2,
        episodes_per_meta_file: 3,
        files_per_chunk: 2,
        ..WriteConfig::default()
    }
}

/// Every file under `dir`, relative to it, sorted.
fn files(dir: &Path) -> Vec<String> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).expect("lists").flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).expect("inside");
                out.push(rel.to_string_lossy().into_owned());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// The mean absolute difference of two frame buffers, in 0..255.
fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y) as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn a_dataset_split_over_files_and_chunks_reads_back_like_the_unsplit_one() {
    let data = dataset();
    let whole = common::write_to(&data, "whole");
    let split = common::write_with(&data, "split", &split_cfg());
    assert_split_files(&split);
    assert_episode_locations(&split, &data);

    let one = read_dataset(&whole, &read_cfg()).expect("reads the unsplit dataset");
    let many = read_dataset(&split, &read_cfg()).expect("reads the split dataset");
    std::fs::remove_dir_all(&whole).ok();
    std::fs::remove_dir_all(&split).ok();
    assert_reads_alike(&data, &one.dataset, &many.dataset);
}

/// Episodes 0-2, 3-5 and 6 in data files (0, 0), (0, 1), (1, 0); 0-1, 2-3, 4-5 and 6 in
/// video files (0, 0), (0, 1), (1, 0), (1, 1); 0-2, 3-5 and 6 in episodes files; 2 files a
/// chunk in `info.json`.
fn assert_split_files(split: &Path) {
    let mut want = vec![
        "data/chunk-000/file-000.parquet".to_string(),
        "data/chunk-000/file-001.parquet".into(),
        "data/chunk-001/file-000.parquet".into(),
        "meta/episodes/chunk-000/file-000.parquet".into(),
        "meta/episodes/chunk-000/file-001.parquet".into(),
        "meta/episodes/chunk-001/file-000.parquet".into(),
        "meta/info.json".into(),
        "meta/stats.json".into(),
        "meta/tasks.parquet".into(),
    ];
    for cam in CAMERA_NAMES {
        for f in [
            "chunk-000/file-000",
            "chunk-000/file-001",
            "chunk-001/file-000",
            "chunk-001/file-001",
        ] {
            want.push(format!("videos/observation.images.{cam}/{f}.mp4"));
        }
    }
    want.sort();
    assert_eq!(files(split), want);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(split.join("meta/info.json")).expect("info"))
            .expect("json");
    assert_eq!(info["chunks_size"], 2);
}

/// An episode's row in `meta/episodes`: its index; its data, head video and episodes files
/// (chunk, file); and its head video's `from_timestamp`.
type Location = (i64, (i64, i64), (i64, i64), (i64, i64), f64);

/// Every episode's [`Location`], from the three episodes files in order.
fn locations(split: &Path) -> Vec<Location> {
    let mut rows = Vec::new();
    for f in [
        "chunk-000/file-000",
        "chunk-000/file-001",
        "chunk-001/file-000",
    ] {
        let t = Table::read(&split.join(format!("meta/episodes/{f}.parquet"))).expect("reads");
        let col = |c: &str| t.i64s(c).expect("column");
        let (episode, data_chunk, data_file) = (
            col("episode_index"),
            col("data/chunk_index"),
            col("data/file_index"),
        );
        let (video_chunk, video_file) = (
            col("videos/observation.images.head/chunk_index"),
            col("videos/observation.images.head/file_index"),
        );
        let (meta_chunk, meta_file) = (
            col("meta/episodes/chunk_index"),
            col("meta/episodes/file_index"),
        );
        let from = t
            .f64s("videos/observation.images.head/from_timestamp")
            .expect("from");
        for (i, from) in from.into_iter().enumerate() {
            rows.push((
                episode[i],
                (data_chunk[i], data_file[i]),
                (video_chunk[i], video_file[i]),
                (meta_chunk[i], meta_file[i]),
                from,
            ));
        }
    }
    rows
}

/// The episodes files say where each episode lives; an episode's frames start where the
/// previous episode of its video file ends.
fn assert_episode_locations(split: &Path, data: &Dataset) {
    let rows = locations(split);
    let fps = 10.0;
    let len = |e: usize| data.episodes[e].len() as f64 / fps;
    let (a, b, c) = ((0, 0), (0, 1), (1, 0));
    let expected = [
        (0, a, a, a, 0.0),
        (1, a, a, a, len(0)),
        (2, a, b, a, 0.0),
        (3, b, b, b, len(2)),
        (4, b, c, b, 0.0),
        (5, b, c, b, len(4)),
        (6, c, (1, 1), c, 0.0),
    ];
    assert_eq!(rows.len(), expected.len());
    for (got, want) in rows.iter().zip(expected) {
        assert_eq!(
            (got.0, got.1, got.2, got.3),
            (want.0, want.1, want.2, want.3)
        );
        assert!(
            (got.4 - want.4).abs() < 1e-9,
            "episode {}: from {} != {}",
            got.0,
            got.4,
            want.4
        );
    }
}

/// The split read `m` has the source `data`'s instructions, seeds, states, actions and
/// phases, the unsplit read `o`'s statistics and boxes, and frames close to both.
fn assert_reads_alike(data: &Dataset, o: &Dataset, m: &Dataset) {
    assert_eq!(m.instruction, o.instruction);
    assert_eq!(m.norm_stats, o.norm_stats);
    assert_eq!(m.episodes.len(), data.episodes.len());
    let same = o
        .episodes
        .iter()
        .zip(&m.episodes)
        .filter(|(a, b)| a.images == b.images)
        .count();
    eprintln!(
        "{same} of {} episodes' frames bit-identical to the unsplit read's",
        o.episodes.len()
    );
    let side = data.image_side();
    for (e, ((src, eo), em)) in data
        .episodes
        .iter()
        .zip(&o.episodes)
        .zip(&m.episodes)
        .enumerate()
    {
        assert_eq!(em.instruction, src.instruction, "episode {e}");
        assert_eq!(em.instruction, eo.instruction, "episode {e}");
        assert_eq!(em.seed, src.seed, "episode {e}");
        assert_eq!(em.states, src.states, "episode {e}");
        assert_eq!(em.actions, src.actions, "episode {e}");
        assert_eq!(em.phases, src.phases, "episode {e}");
        assert_eq!(em.gt_boxes, eo.gt_boxes, "episode {e}");
        assert_eq!(em.object_boxes, eo.object_boxes, "episode {e}");
        assert_frames_close(e, src, eo, em, side);
    }
}

/// Episode `e`'s frames as the split read `em` has them: each one closest to its own source
/// frame of `src` among its episode's, so none comes from a neighbour across a file boundary,
/// and within the codec's loss of the unsplit read `eo`'s (a video file of other episodes is
/// another AV1 stream, so the bits may differ).
fn assert_frames_close(
    e: usize,
    src: &EpisodeRecord,
    eo: &EpisodeRecord,
    em: &EpisodeRecord,
    side: usize,
) {
    let plane = VIEWS * 3 * side * side;
    assert_eq!(em.images.len(), src.images.len(), "episode {e}");
    let frame = |x: &[u8], t: usize| x[t * plane..(t + 1) * plane].to_vec();
    for t in 0..src.len() {
        let got = frame(&em.images, t);
        let own = mean_abs(&got, &frame(&src.images, t));
        for u in
            (0..src.len()).filter(|&u| u != t && frame(&src.images, u) != frame(&src.images, t))
        {
            let other = mean_abs(&got, &frame(&src.images, u));
            assert!(
                own < other,
                "episode {e} frame {t}: {own} to its own, {other} to frame {u}"
            );
        }
        assert!(
            own <= 3.0,
            "episode {e} frame {t}: mean error {own} against its source"
        );
        let unsplit = mean_abs(&got, &frame(&eo.images, t));
        assert!(
            unsplit <= 3.0,
            "episode {e} frame {t}: {unsplit} from the unsplit read"
        );
    }
}

#[test]
fn a_split_of_zero_is_refused_naming_it() {
    let data = dataset();
    for (name, cfg) in [
        (
            "episodes_per_data_file",
            WriteConfig {
                episodes_per_data_file: 0,
                ..WriteConfig::default()
            },
        ),
        (
            "episodes_per_video_file",
            WriteConfig {
                episodes_per_video_file: 0,
                ..WriteConfig::default()
            },
        ),
        (
            "episodes_per_meta_file",
            WriteConfig {
                episodes_per_meta_file: 0,
                ..WriteConfig::default()
            },
        ),
        (
            "files_per_chunk",
            WriteConfig {
                files_per_chunk: 0,
                ..WriteConfig::default()
            },
        ),
    ] {
        let dir = common::tmp("zero");
        let err = write_dataset(&data, &dir, &cfg).expect_err("0 is refused");
        assert!(
            matches!(&err, LeRobotError::InvalidArgument { what, .. } if what.ends_with(name)),
            "{name}: {err}"
        );
        assert!(!dir.exists(), "nothing written");
    }
}

/// The split dataset, broken by `breaker`, read.
fn refused(name: &str, breaker: impl FnOnce(&Path)) -> LeRobotError {
    let dir: PathBuf = common::write_with(&dataset(), name, &split_cfg());
    breaker(&dir);
    let read = read_dataset(&dir, &read_cfg());
    std::fs::remove_dir_all(&dir).ok();
    match read {
        Ok(_) => panic!("{name}: the broken dataset was read"),
        Err(e) => e,
    }
}

/// Sets column `column` of the episodes file `file` (under `meta/episodes/`) to `values`.
fn set_meta(dir: &Path, file: &str, column: &str, values: Vec<i64>) {
    rewrite(
        &dir.join(format!("meta/episodes/{file}.parquet")),
        |name, _| (name == column).then(|| Arc::new(Int64Array::from(values.clone())) as ArrayRef),
    );
}

#[test]
fn a_split_dataset_whose_metadata_disagrees_with_its_files_is_refused_naming_the_file() {
    // Episode 3 said to be in data file (0, 0), which holds episodes 0-2.
    let err = refused("wrong-file", |d| {
        set_meta(d, "chunk-000/file-001", "data/file_index", vec![0, 1, 1])
    });
    assert!(
        matches!(&err, LeRobotError::Field { path, field, reason }
            if path.ends_with("data/chunk-000/file-000.parquet")
                && field == "episode_index"
                && reason.contains("no rows of episode 3")
                && reason.contains("data/chunk-000/file-001.parquet")),
        "{err}"
    );

    // A data file that is not there.
    let err = refused("missing-file", |d| {
        std::fs::remove_file(d.join("data/chunk-001/file-000.parquet")).expect("removes")
    });
    assert!(
        err.to_string().contains("data/chunk-001/file-000.parquet"),
        "{err}"
    );

    // A video file that is not there.
    let err = refused("missing-video", |d| {
        std::fs::remove_file(d.join("videos/observation.images.wrist_right/chunk-001/file-001.mp4"))
            .expect("removes")
    });
    assert!(
        matches!(&err, LeRobotError::Video { path, .. }
            if path.ends_with("videos/observation.images.wrist_right/chunk-001/file-001.mp4")),
        "{err}"
    );

    // Episode 6, the last episodes file's, listed again in the first one's.
    let err = refused("twice", |d| {
        set_meta(d, "chunk-000/file-000", "episode_index", vec![0, 1, 6])
    });
    assert!(
        matches!(&err, LeRobotError::Field { path, field, reason }
            if path.ends_with("meta/episodes")
                && field == "episode_index"
                && reason.contains("episode 6 is listed twice")),
        "{err}"
    );
}
