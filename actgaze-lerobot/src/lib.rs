//! LeRobot dataset format v3.0 for actgaze: the dataset layer that turns a LeRobot dataset on
//! disk into the demonstrations the trainer takes ([`read_dataset`] into an
//! [`actgaze_sim::Dataset`]), and the simulator's demonstrations into a LeRobot dataset
//! ([`write_dataset`]) that LeRobot, rerun and the Hugging Face viewer open.
//!
//! The layout is LeRobot's: `meta/info.json` (version `v3.0`, fps, features, path templates),
//! `meta/stats.json`, `meta/tasks.parquet`, `meta/episodes/chunk-XXX/file-YYY.parquet`,
//! `data/chunk-XXX/file-YYY.parquet` and `videos/<camera key>/chunk-XXX/file-YYY.mp4` (AV1),
//! a frame found at its episode's `from_timestamp` plus its own `timestamp`. Parquet goes
//! through the Apache Arrow crates, video through the system's libav (`ffmpeg-next`; Debian's
//! FFmpeg 5.1 with libsvtav1 and libdav1d).
//!
//! Our writer adds four per-frame columns, described in `info.json`'s `features` and its
//! `actgaze` block: [`EXT_PHASE`], [`EXT_GT_COUNT`], [`EXT_GT_BOXES`] (the ground-truth
//! relevance boxes S_GT needs) and [`EXT_OBJECT_BOXES`]; the reader uses them when present and
//! otherwise reads a foreign dataset without boxes ([`LeRobotData::has_gt_boxes`]).
//!
//! A dataset may hold several tasks, one per episode (each [`actgaze_sim::EpisodeRecord`] carries
//! its instruction), and may be split into several `chunk-XXX/file-YYY` data, video and
//! episodes files; the reader follows each episode's metadata, the writer splits by episode
//! counts ([`WriteConfig`]). Frames that are not square are padded to the model's side keeping
//! their aspect ratio (openpi's `resize_with_pad`) or stretched ([`video::ResizeMode`]).
//!
//! Main types: [`ReadConfig`] (camera keys per view, state and action keys, side, resize mode,
//! norm), [`LeRobotData`], [`WriteConfig`] (video settings, episodes per file, files per chunk),
//! [`LeRobotError`]. This crate knows nothing of burn, the
//! policy or the trainer; it imports only core and sim.
//!
//! ```no_run
//! // Needs the `video` feature to run (the system's FFmpeg); the round-trip test runs it.
//! use actgaze_core::{NormKind, TaskName, config::SimConfig};
//! use actgaze_lerobot::{ReadConfig, WriteConfig, read_dataset, write_dataset};
//!
//! let sim = SimConfig { supersample: 1, ..SimConfig::default() };
//! let data = actgaze_sim::Dataset::generate(TaskName::Straw, 1, 0, &sim, NormKind::ZScore)?;
//! let dir = std::env::temp_dir().join(format!("actgaze-lerobot-doc-{}", std::process::id()));
//! write_dataset(&data, &dir, &WriteConfig::default())?;
//! let back = read_dataset(&dir, &ReadConfig::actgaze(&sim, TaskName::Straw, NormKind::ZScore))?;
//! assert_eq!(back.dataset.episodes[0].states, data.episodes[0].states);
//! assert!(back.has_gt_boxes);
//! # std::fs::remove_dir_all(&dir).ok();
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod error;
pub mod images;
pub mod info;
pub mod read;
pub mod stats;
pub mod table;
pub mod video;
pub mod write;

pub use error::{LeRobotError, Result};
pub use info::{Feature, Info};
pub use read::{LeRobotData, ReadConfig, read_dataset};
pub use video::VideoConfig;
pub use write::{WriteConfig, Written, write_dataset};

/// The LeRobot format version this crate reads and writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// `meta/info.json`.
pub const INFO_PATH: &str = "meta/info.json";
/// `meta/stats.json`.
pub const STATS_PATH: &str = "meta/stats.json";
/// `meta/tasks.parquet`.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// The episodes' metadata directory.
pub const EPISODES_DIR: &str = "meta/episodes";
/// The episodes' metadata files.
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// The frame data files (`data_path` of `info.json`).
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// The video files (`video_path` of `info.json`).
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// The state feature our writer uses.
pub const STATE_KEY: &str = "observation.state";
/// The action feature our writer uses.
pub const ACTION_KEY: &str = "action";
/// Extra column: the expert's phase index per frame (int64).
pub const EXT_PHASE: &str = "actgaze.phase";
/// Extra column: per view, how many ground-truth boxes are used (int64 `[3]`).
pub const EXT_GT_COUNT: &str = "actgaze.gt_box_count";
/// Extra column: per view, the ground-truth relevance boxes (float32 `[3 * MAX_BOXES * 4]`,
/// `x0, y0, x1, y1` pixels, -1 in unused slots).
pub const EXT_GT_BOXES: &str = "actgaze.gt_boxes";
/// Extra column: per view, the two object boxes (float32 `[3 * 2 * 4]`, -1 where not visible).
pub const EXT_OBJECT_BOXES: &str = "actgaze.object_boxes";

/// The video feature our writer gives camera `view` (`observation.images.<view>`).
pub fn camera_key(view: &str) -> String {
    format!("observation.images.{view}")
}
