//! The writer: an actgaze [`Dataset`] (the simulator's demonstrations, or states and actions of
//! any widths) as a LeRobot v3.0 dataset, built in a temporary directory beside the output and
//! renamed into place.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use actgaze_core::PixelBox;
use actgaze_sim::observation::{MAX_BOXES, VIEWS};
use actgaze_sim::{CAMERA_NAMES, Dataset, OBJECTS};
use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{Array, ArrayRef, Float32Array, Float64Array, Int64Array, LargeStringArray};
use arrow_schema::{DataType, Field};
use serde_json::{Map, Value, json};

use crate::error::{LeRobotError, Result};
use crate::stats::{image_stats, vector_stats};
use crate::table::{Column, f32_rows, i64_rows, image_column, write_parquet};
use crate::video::{VideoConfig, codec_name, encode};
use crate::{
    ACTION_KEY, CODEBASE_VERSION, DATA_PATH, EPISODES_PATH, EXT_GT_BOXES, EXT_GT_COUNT,
    EXT_OBJECT_BOXES, EXT_PHASE, STATE_KEY, TASKS_PATH, VIDEO_PATH, camera_key,
};

/// How [`write_dataset`] writes: the video settings, and how the dataset is split into files.
///
/// LeRobot starts a new data or video file when one grows past `data_files_size_in_mb` or
/// `video_files_size_in_mb`, between episodes, and a new `chunk-XXX` directory after
/// `chunks_size` files; this writer splits by episode counts instead, so that a split is
/// exact and small datasets can be split too. An episode always lies in one data file and,
/// per camera, one video file. The default writes one file of each kind.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteConfig {
    /// The video encoder settings.
    pub video: VideoConfig,
    /// Episodes per `data/chunk-XXX/file-YYY.parquet` (at least 1).
    pub episodes_per_data_file: usize,
    /// Episodes per `videos/<camera>/chunk-XXX/file-YYY.mp4`, for every camera (at least 1).
    pub episodes_per_video_file: usize,
    /// Episodes per `meta/episodes/chunk-XXX/file-YYY.parquet` (at least 1).
    pub episodes_per_meta_file: usize,
    /// Files per `chunk-XXX` directory, of each kind (`chunks_size` of `info.json`; LeRobot's
    /// default is 1000; at least 1).
    pub files_per_chunk: usize,
    /// Store the cameras as image features (dtype `image`, each frame's PNG in the data
    /// files, as LeRobot writes with `use_videos=False`) instead of AV1 videos.
    pub image_features: bool,
}

impl Default for WriteConfig {
    fn default() -> Self {
        WriteConfig {
            video: VideoConfig::default(),
            episodes_per_data_file: usize::MAX,
            episodes_per_video_file: usize::MAX,
            episodes_per_meta_file: usize::MAX,
            files_per_chunk: 1000,
            image_features: false,
        }
    }
}

/// What [`write_dataset`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    /// The dataset directory.
    pub dir: PathBuf,
    /// Episodes.
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Bytes of every file.
    pub bytes: u64,
}

fn names(list: &[&str]) -> Value {
    json!(list)
}

fn box_names(per_view: usize, label: &str) -> Value {
    let mut out = Vec::new();
    for cam in CAMERA_NAMES {
        for k in 0..per_view {
            for c in ["x0", "y0", "x1", "y1"] {
                out.push(format!("{cam}/{label}{k}/{c}"));
            }
        }
    }
    json!(out)
}

/// The `features` of `data` written at `fps`.
fn features(data: &Dataset, fps: u32, cfg: &WriteConfig) -> Map<String, Value> {
    let side = data.image_side();
    let mut f = Map::new();
    for cam in CAMERA_NAMES {
        if cfg.image_features {
            f.insert(
                camera_key(cam),
                json!({
                    "dtype": "image",
                    "shape": [side, side, 3],
                    "names": ["height", "width", "channels"],
                }),
            );
            continue;
        }
        f.insert(
            camera_key(cam),
            json!({
                "dtype": "video",
                "shape": [side, side, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": side,
                    "video.width": side,
                    "video.codec": codec_name(&cfg.video.encoder),
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": false,
                },
            }),
        );
    }
    f.insert(
        STATE_KEY.into(),
        json!({"dtype": "float32", "shape": [data.state_dim()], "names": data.state_names}),
    );
    f.insert(
        ACTION_KEY.into(),
        json!({"dtype": "float32", "shape": [data.action_dim()], "names": data.action_names}),
    );
    f.insert(
        EXT_PHASE.into(),
        json!({"dtype": "int64", "shape": [1], "names": null}),
    );
    f.insert(
        EXT_GT_COUNT.into(),
        json!({"dtype": "int64", "shape": [VIEWS], "names": names(&CAMERA_NAMES)}),
    );
    f.insert(
        EXT_GT_BOXES.into(),
        json!({"dtype": "float32", "shape": [VIEWS * MAX_BOXES * 4], "names": box_names(MAX_BOXES, "box")}),
    );
    f.insert(
        EXT_OBJECT_BOXES.into(),
        json!({"dtype": "float32", "shape": [VIEWS * OBJECTS * 4], "names": box_names(OBJECTS, "object")}),
    );
    for (k, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        f.insert(
            k.into(),
            json!({"dtype": dtype, "shape": [1], "names": null}),
        );
    }
    f
}

/// What the `actgaze` block of `info.json` says about the extra columns.
fn extension_doc() -> Value {
    json!({
        EXT_PHASE: "the expert's task phase, an index into approach, grasp, lift, transport, align, insert",
        EXT_GT_COUNT: "per camera view, how many of its ground-truth relevance boxes are used",
        EXT_GT_BOXES: format!("per view, {MAX_BOXES} ground-truth relevance boxes x0, y0, x1, y1 in pixels of the stored frame (x1, y1 exclusive); unused slots are -1; what S_GT scores against"),
        EXT_OBJECT_BOXES: format!("per view, the {OBJECTS} object boxes (manipulated object, then target) x0, y0, x1, y1 in pixels; -1 where the object is not visible"),
    })
}

fn frames_of_camera(data: &Dataset, view: usize) -> Vec<u8> {
    let side = data.image_side();
    let plane = side * side;
    let mut out = Vec::with_capacity(data.frames() * 3 * plane);
    for ep in &data.episodes {
        for t in 0..ep.len() {
            let chw = &ep.frame_bytes(t, side)[view * 3 * plane..(view + 1) * 3 * plane];
            for p in 0..plane {
                for c in 0..3 {
                    out.push(chw[c * plane + p]);
                }
            }
        }
    }
    out
}

/// Writes `data` into `out` as a LeRobot v3.0 dataset: the data files, the video files of each
/// camera (AV1) and the episodes' metadata files, as many as `cfg` splits them into (one each
/// by default), the tasks (the dataset's instruction as `task_index` 0, then every other
/// instruction of its episodes, each episode's rows carrying its own), the statistics and
/// `info.json`, with the
/// simulator's extra per-frame columns ([`crate::EXT_GT_BOXES`] and the others) described in
/// `features` and in `info.json`'s `actgaze` block. The state and action features are as wide
/// as [`Dataset::state_names`] and [`Dataset::action_names`]; a dataset of other widths than
/// the simulator's ([`Dataset::has_sim_widths`]) is not the simulator's demonstrations, so it
/// gets no `actgaze` block and reads back as a foreign dataset (no boxes, no simulator). The
/// files are written into a temporary directory beside `out` and renamed into place at the end,
/// so an interrupted write leaves no half-written dataset.
///
/// # Errors
/// [`LeRobotError::InvalidArgument`] when `out` exists, a split of `cfg` is 0, the dataset is
/// empty, an episode has no object boxes or states or actions of another width than the
/// dataset's names, or the fps is not a whole number; video, parquet and I/O errors naming the
/// file.
pub fn write_dataset(data: &Dataset, out: &Path, cfg: &WriteConfig) -> Result<Written> {
    for (name, n) in [
        ("episodes_per_data_file", cfg.episodes_per_data_file),
        ("episodes_per_video_file", cfg.episodes_per_video_file),
        ("episodes_per_meta_file", cfg.episodes_per_meta_file),
        ("files_per_chunk", cfg.files_per_chunk),
    ] {
        if n == 0 {
            return Err(LeRobotError::invalid(
                format!("WriteConfig.{name}"),
                "must be at least 1",
            ));
        }
    }
    if out.exists() {
        return Err(LeRobotError::invalid(
            "out",
            format!("{} exists; choose another directory", out.display()),
        ));
    }
    if data.episodes.is_empty() {
        return Err(LeRobotError::invalid("dataset", "has no episodes"));
    }
    if let Some(i) = data.episodes.iter().position(|e| !e.has_object_boxes()) {
        return Err(LeRobotError::invalid(
            "dataset",
            format!(
                "episode {i} has no object boxes, one per step (read from a LeRobot dataset \
                 without them?); the export writes them with every frame"
            ),
        ));
    }
    let widths = (data.state_dim(), data.action_dim());
    if let Some(i) = data
        .episodes
        .iter()
        .position(|e| (e.states.width(), e.actions.width()) != widths)
    {
        return Err(LeRobotError::invalid(
            "dataset",
            format!(
                "episode {i} has states {} and actions {} wide, the dataset's names say {} and {}",
                data.episodes[i].states.width(),
                data.episodes[i].actions.width(),
                widths.0,
                widths.1
            ),
        ));
    }
    let fps_f = data.fps();
    let fps = fps_f.round() as u32;
    if (fps as f32 - fps_f).abs() > 1e-6 || fps == 0 {
        return Err(LeRobotError::invalid(
            "sim.control_hz",
            format!("{fps_f} frames per second; LeRobot stores a whole number"),
        ));
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| LeRobotError::io("remove", &tmp, e))?;
    }
    let result = write_into(data, &tmp, fps, cfg);
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if let Err(e) = std::fs::rename(&tmp, out) {
        // Another job put a dataset at `out` in between: leave it, and no half of ours.
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(LeRobotError::io("rename into place", out, e));
    }
    Ok(Written {
        dir: out.to_path_buf(),
        episodes: data.episodes.len(),
        frames: data.frames(),
        bytes: dir_bytes(out),
    })
}

fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                total += dir_bytes(&p);
            } else if let Ok(m) = e.metadata() {
                total += m.len();
            }
        }
    }
    total
}

/// Where episode `e` goes when every file holds `per_file` episodes and every chunk directory
/// `per_chunk` files: `(chunk_index, file_index)`, LeRobot's numbering (the file index starts
/// again at 0 in each chunk).
fn file_of(e: usize, per_file: usize, per_chunk: usize) -> (i64, i64) {
    let k = e / per_file;
    ((k / per_chunk) as i64, (k % per_chunk) as i64)
}

/// The episodes `0..n` in runs of `per_file`: each run's first episode and its end.
fn runs(n: usize, per_file: usize) -> impl Iterator<Item = std::ops::Range<usize>> {
    (0..n)
        .step_by(per_file)
        .map(move |a| a..a.saturating_add(per_file).min(n))
}

/// Writes every file of `data` under `root`, one named step per file kind: the data files
/// (the frame columns, and with image features each camera's PNGs), the video files, the
/// episodes files, the tasks, the statistics and `info.json`.
fn write_into(data: &Dataset, root: &Path, fps: u32, cfg: &WriteConfig) -> Result<()> {
    // The tasks: the dataset's instruction first (task_index 0), then the episodes' others.
    let instructions = data.instructions();
    let frames = FrameValues::gather(data, fps, &instructions);
    let mut stats = frames.stats(data);
    let mut columns = frames.into_columns(data);
    let camera_frames = cameras(data, cfg, &mut stats, &mut columns)?;
    let layout = Layout::new(data, cfg);
    write_data_files(root, &columns, &layout, cfg)?;
    write_videos(root, &camera_frames, &layout, data.image_side(), fps, cfg)?;
    write_episodes(root, data, &layout, fps, cfg)?;
    write_tasks(root, &instructions)?;
    write_json(&root.join(crate::STATS_PATH), &Value::Object(stats))?;
    write_json(
        &root.join(crate::INFO_PATH),
        &info_json(data, fps, cfg, instructions.len()),
    )
}

/// The values of every column of the data files but the cameras', one row per frame, the
/// episodes one after another.
#[derive(Debug, Default)]
struct FrameValues {
    /// `[frames, state width]`, row-major.
    state: Vec<f32>,
    /// `[frames, action width]`, row-major.
    action: Vec<f32>,
    /// Seconds since the episode's first frame.
    timestamp: Vec<f32>,
    /// The frame's step in its episode.
    frame_index: Vec<i64>,
    /// The frame's episode.
    episode_index: Vec<i64>,
    /// The frame's row in the whole dataset.
    index: Vec<i64>,
    /// The episode's instruction, as its row in `meta/tasks.parquet`.
    task_index: Vec<i64>,
    /// [`EXT_PHASE`].
    phase: Vec<i64>,
    /// [`EXT_GT_COUNT`], `[frames, VIEWS]`.
    gt_count: Vec<i64>,
    /// [`EXT_GT_BOXES`], `[frames, VIEWS * MAX_BOXES * 4]`.
    gt_boxes: Vec<f32>,
    /// [`EXT_OBJECT_BOXES`], `[frames, VIEWS * OBJECTS * 4]`.
    object_boxes: Vec<f32>,
}

/// A box as four values `x0, y0, x1, y1`, or -1 in each for an unused slot.
fn box_values(b: Option<&PixelBox>) -> [f32; 4] {
    match b {
        Some(b) => [b.x0, b.y0, b.x1, b.y1],
        None => [-1.0; 4],
    }
}

impl FrameValues {
    /// Every frame of `data` at `fps`, its task the position of its episode's instruction in
    /// `instructions`.
    fn gather(data: &Dataset, fps: u32, instructions: &[&str]) -> FrameValues {
        let task_of = |e: &actgaze_sim::EpisodeRecord| -> i64 {
            instructions
                .iter()
                .position(|i| *i == e.instruction)
                .expect("every episode's instruction is listed") as i64
        };
        let mut v = FrameValues::default();
        let mut g = 0i64;
        for (e, ep) in data.episodes.iter().enumerate() {
            let task = task_of(ep);
            for t in 0..ep.len() {
                v.state.extend_from_slice(&ep.states[t]);
                v.action.extend_from_slice(&ep.actions[t]);
                v.timestamp.push(t as f32 / fps as f32);
                v.frame_index.push(t as i64);
                v.episode_index.push(e as i64);
                v.index.push(g);
                v.task_index.push(task);
                v.phase.push(ep.phases[t].index() as i64);
                for view in &ep.gt_boxes[t] {
                    v.gt_count.push(view.len().min(MAX_BOXES) as i64);
                    for k in 0..MAX_BOXES {
                        v.gt_boxes.extend_from_slice(&box_values(view.get(k)));
                    }
                }
                for view in &ep.object_boxes[t] {
                    for b in view {
                        v.object_boxes.extend_from_slice(&box_values(b.as_ref()));
                    }
                }
                g += 1;
            }
        }
        v
    }

    /// Each column's statistics, as `meta/stats.json` has them (integer columns with integer
    /// `min` and `max`).
    fn stats(&self, data: &Dataset) -> Map<String, Value> {
        let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        let i64s = |v: &[i64]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        let columns = [
            (STATE_KEY, f64s(&self.state), data.state_dim(), false),
            (ACTION_KEY, f64s(&self.action), data.action_dim(), false),
            ("timestamp", f64s(&self.timestamp), 1, false),
            ("frame_index", i64s(&self.frame_index), 1, true),
            ("episode_index", i64s(&self.episode_index), 1, true),
            ("index", i64s(&self.index), 1, true),
            ("task_index", i64s(&self.task_index), 1, true),
            (EXT_PHASE, i64s(&self.phase), 1, true),
            (EXT_GT_COUNT, i64s(&self.gt_count), VIEWS, true),
            (
                EXT_GT_BOXES,
                f64s(&self.gt_boxes),
                VIEWS * MAX_BOXES * 4,
                false,
            ),
            (
                EXT_OBJECT_BOXES,
                f64s(&self.object_boxes),
                VIEWS * OBJECTS * 4,
                false,
            ),
        ];
        columns
            .into_iter()
            .map(|(key, rows, width, integer)| (key.into(), vector_stats(&rows, width, integer)))
            .collect()
    }

    /// The columns of the data files (before the cameras'), in their order.
    fn into_columns(self, data: &Dataset) -> Vec<Column> {
        vec![
            (STATE_KEY.into(), f32_rows(self.state, data.state_dim())),
            (ACTION_KEY.into(), f32_rows(self.action, data.action_dim())),
            (EXT_PHASE.into(), ints(self.phase)),
            (EXT_GT_COUNT.into(), i64_rows(self.gt_count, VIEWS)),
            (
                EXT_GT_BOXES.into(),
                f32_rows(self.gt_boxes, VIEWS * MAX_BOXES * 4),
            ),
            (
                EXT_OBJECT_BOXES.into(),
                f32_rows(self.object_boxes, VIEWS * OBJECTS * 4),
            ),
            (
                "timestamp".into(),
                Arc::new(Float32Array::from(self.timestamp)),
            ),
            ("frame_index".into(), ints(self.frame_index)),
            ("episode_index".into(), ints(self.episode_index)),
            ("index".into(), ints(self.index)),
            ("task_index".into(), ints(self.task_index)),
        ]
    }
}

/// An int64 column.
fn ints(values: Vec<i64>) -> ArrayRef {
    Arc::new(Int64Array::from(values))
}

/// The cameras, in [`CAMERA_NAMES`] order: each one's statistics into `stats` and, with image
/// features, its frames as a PNG column of the data files into `columns`. Returns the frames
/// (`[frames, side, side, 3]` each) of the cameras stored as videos: every camera's, or none
/// with image features.
fn cameras(
    data: &Dataset,
    cfg: &WriteConfig,
    stats: &mut Map<String, Value>,
    columns: &mut Vec<Column>,
) -> Result<Vec<Vec<u8>>> {
    let side = data.image_side();
    let mut camera_frames = Vec::with_capacity(VIEWS);
    for (v, cam) in CAMERA_NAMES.iter().enumerate() {
        let hwc = frames_of_camera(data, v);
        stats.insert(camera_key(cam), image_stats(&chw_frames(&hwc, side), side));
        if cfg.image_features {
            columns.push((camera_key(cam), png_column(&hwc, side, cam)?));
        } else {
            camera_frames.push(hwc);
        }
    }
    Ok(camera_frames)
}

/// Camera `cam`'s frames (`[frames, side, side, 3]`) as an image column, one PNG a frame.
fn png_column(hwc: &[u8], side: usize, cam: &str) -> Result<ArrayRef> {
    let png = hwc
        .chunks_exact(side * side * 3)
        .map(|frame| actgaze_core::run::encode_png(frame, side, side))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| LeRobotError::invalid(camera_key(cam), e))?;
    Ok(image_column(png))
}

/// Where every episode goes: its rows in the whole dataset, and the data, video and episodes
/// files it lies in, `(chunk_index, file_index)` as [`file_of`] numbers them.
#[derive(Debug, Clone, PartialEq)]
struct Layout {
    /// Each episode's frames.
    lengths: Vec<i64>,
    /// Each episode's first row in the whole dataset (`dataset_from_index`).
    from: Vec<i64>,
    /// One past each episode's last row (`dataset_to_index`).
    to: Vec<i64>,
    /// Each episode's data file.
    data_file: Vec<(i64, i64)>,
    /// Each episode's video file, every camera's alike.
    video_file: Vec<(i64, i64)>,
    /// Each episode's first frame in its video file: the frames of the episodes before it
    /// there.
    video_from: Vec<i64>,
    /// Each episode's episodes file.
    meta_file: Vec<(i64, i64)>,
}

impl Layout {
    /// The layout of `data`'s episodes, split into files as `cfg` says.
    fn new(data: &Dataset, cfg: &WriteConfig) -> Layout {
        let n_eps = data.episodes.len();
        let lengths: Vec<i64> = data.episodes.iter().map(|e| e.len() as i64).collect();
        let mut from = Vec::with_capacity(n_eps);
        let mut acc = 0i64;
        for &l in &lengths {
            from.push(acc);
            acc += l;
        }
        let to = from.iter().zip(&lengths).map(|(a, l)| a + l).collect();
        let mut video_from = Vec::with_capacity(n_eps);
        for run in runs(n_eps, cfg.episodes_per_video_file) {
            video_from.extend(run.clone().map(|e| from[e] - from[run.start]));
        }
        let files = |per_file: usize| -> Vec<(i64, i64)> {
            (0..n_eps)
                .map(|e| file_of(e, per_file, cfg.files_per_chunk))
                .collect()
        };
        Layout {
            data_file: files(cfg.episodes_per_data_file),
            video_file: files(cfg.episodes_per_video_file),
            meta_file: files(cfg.episodes_per_meta_file),
            lengths,
            from,
            to,
            video_from,
        }
    }

    /// How many episodes.
    fn episodes(&self) -> usize {
        self.lengths.len()
    }

    /// The rows of the episodes `run` (consecutive) in the whole dataset.
    fn rows(&self, run: &std::ops::Range<usize>) -> std::ops::Range<usize> {
        self.from[run.start] as usize..self.to[run.end - 1] as usize
    }
}

/// Writes the data files: runs of `episodes_per_data_file` episodes, each file their rows of
/// every column, with the `huggingface` features `datasets` reads beside them.
fn write_data_files(
    root: &Path,
    columns: &[Column],
    layout: &Layout,
    cfg: &WriteConfig,
) -> Result<()> {
    let hf = huggingface_features(columns);
    for run in runs(layout.episodes(), cfg.episodes_per_data_file) {
        let (c, f) = layout.data_file[run.start];
        let rows = layout.rows(&run);
        let sliced = columns
            .iter()
            .map(|(name, a)| (name.clone(), a.slice(rows.start, rows.len())))
            .collect();
        write_parquet(
            &root.join(crate::info::fill_template(DATA_PATH, "", c, f)),
            sliced,
            HashMap::from([("huggingface".to_string(), hf.clone())]),
        )?;
    }
    Ok(())
}

/// Writes the video files: per camera of `camera_frames` (none with image features), runs of
/// `episodes_per_video_file` episodes back to back in one AV1 file at `fps`; an episode starts
/// at `from_timestamp`, its frames before it in that file ([`Layout::video_from`]) over fps.
fn write_videos(
    root: &Path,
    camera_frames: &[Vec<u8>],
    layout: &Layout,
    side: usize,
    fps: u32,
    cfg: &WriteConfig,
) -> Result<()> {
    let frame_bytes = side * side * 3;
    for (cam, hwc) in CAMERA_NAMES.iter().zip(camera_frames) {
        let key = camera_key(cam);
        for run in runs(layout.episodes(), cfg.episodes_per_video_file) {
            let (c, f) = layout.video_file[run.start];
            let rows = layout.rows(&run);
            let bytes = rows.start * frame_bytes..rows.end * frame_bytes;
            let frames: Vec<&[u8]> = hwc[bytes].chunks_exact(frame_bytes).collect();
            let path = root.join(crate::info::fill_template(VIDEO_PATH, &key, c, f));
            encode(&path, &frames, side, side, fps, &cfg.video)?;
        }
    }
    Ok(())
}

/// The columns of `meta/episodes`, one row per episode: its index, task, length, data file
/// and rows, per video camera its video file and span there in seconds at `fps`, its episodes
/// file, and our seed and success.
fn episode_columns(data: &Dataset, layout: &Layout, fps: u32, cfg: &WriteConfig) -> Vec<Column> {
    let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new(
        "element",
        DataType::Utf8,
        true,
    )));
    for ep in &data.episodes {
        tasks.values().append_value(&ep.instruction);
        tasks.append(true);
    }
    let part = |files: &[(i64, i64)], which: fn(&(i64, i64)) -> i64| {
        ints(files.iter().map(which).collect())
    };
    let secs = |v: &[i64]| -> ArrayRef {
        Arc::new(Float64Array::from(
            v.iter().map(|&x| x as f64 / fps as f64).collect::<Vec<_>>(),
        ))
    };
    let mut ep_cols: Vec<Column> = vec![
        (
            "episode_index".into(),
            ints((0..layout.episodes() as i64).collect()),
        ),
        ("tasks".into(), Arc::new(tasks.finish())),
        ("length".into(), ints(layout.lengths.clone())),
        ("data/chunk_index".into(), part(&layout.data_file, |p| p.0)),
        ("data/file_index".into(), part(&layout.data_file, |p| p.1)),
        ("dataset_from_index".into(), ints(layout.from.clone())),
        ("dataset_to_index".into(), ints(layout.to.clone())),
    ];
    let video_to: Vec<i64> = layout
        .video_from
        .iter()
        .zip(&layout.lengths)
        .map(|(a, l)| a + l)
        .collect();
    for cam in CAMERA_NAMES.iter().filter(|_| !cfg.image_features) {
        let key = camera_key(cam);
        ep_cols.push((
            format!("videos/{key}/chunk_index"),
            part(&layout.video_file, |p| p.0),
        ));
        ep_cols.push((
            format!("videos/{key}/file_index"),
            part(&layout.video_file, |p| p.1),
        ));
        ep_cols.push((
            format!("videos/{key}/from_timestamp"),
            secs(&layout.video_from),
        ));
        ep_cols.push((format!("videos/{key}/to_timestamp"), secs(&video_to)));
    }
    ep_cols.push((
        "meta/episodes/chunk_index".into(),
        part(&layout.meta_file, |p| p.0),
    ));
    ep_cols.push((
        "meta/episodes/file_index".into(),
        part(&layout.meta_file, |p| p.1),
    ));
    ep_cols.push((
        "actgaze/seed".into(),
        ints(data.episodes.iter().map(|e| e.seed as i64).collect()),
    ));
    ep_cols.push((
        "actgaze/success".into(),
        ints(data.episodes.iter().map(|e| e.success as i64).collect()),
    ));
    ep_cols
}

/// Writes the episodes files: runs of `episodes_per_meta_file` rows of [`episode_columns`].
fn write_episodes(
    root: &Path,
    data: &Dataset,
    layout: &Layout,
    fps: u32,
    cfg: &WriteConfig,
) -> Result<()> {
    let ep_cols = episode_columns(data, layout, fps, cfg);
    for run in runs(layout.episodes(), cfg.episodes_per_meta_file) {
        let (c, f) = layout.meta_file[run.start];
        let sliced = ep_cols
            .iter()
            .map(|(name, a)| (name.clone(), a.slice(run.start, run.len())))
            .collect();
        write_parquet(
            &root.join(crate::info::fill_template(EPISODES_PATH, "", c, f)),
            sliced,
            HashMap::new(),
        )?;
    }
    Ok(())
}

/// Writes `meta/tasks.parquet`, the `instructions` by `task_index`, in pandas' layout (what
/// `DataFrame.to_parquet` writes): the task strings as the frame's unnamed index, so that
/// LeRobot's `tasks.loc[task]` finds them.
fn write_tasks(root: &Path, instructions: &[&str]) -> Result<()> {
    let pandas = json!({
        "index_columns": [PANDAS_INDEX],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "str", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": PANDAS_INDEX, "pandas_type": "object", "numpy_type": "str", "metadata": null},
        ],
        "attributes": {},
        "creator": {"library": "actgaze-lerobot", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "3.1.2",
    });
    write_parquet(
        &root.join(TASKS_PATH),
        vec![
            (
                "task_index".into(),
                ints((0..instructions.len() as i64).collect()),
            ),
            (
                PANDAS_INDEX.into(),
                Arc::new(LargeStringArray::from(instructions.to_vec())),
            ),
        ],
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    )
}

/// `info.json` of `data` written at `fps` with `total_tasks` tasks: the totals, the split into
/// files, the path templates and the [`features`], and for a dataset of the simulator's widths
/// the `actgaze` block (task, seed, simulator settings and the [`extension_doc`]).
fn info_json(data: &Dataset, fps: u32, cfg: &WriteConfig, total_tasks: usize) -> Value {
    let n_eps = data.episodes.len();
    // Without video features LeRobot writes no video path template.
    let video_path = if cfg.image_features {
        Value::Null
    } else {
        json!(VIDEO_PATH)
    };
    let mut info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "actgaze_sim",
        "total_episodes": n_eps,
        "total_frames": data.frames(),
        "total_tasks": total_tasks,
        "chunks_size": cfg.files_per_chunk,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": format!("0:{n_eps}")},
        "data_path": DATA_PATH,
        "video_path": video_path,
        "features": Value::Object(features(data, fps, cfg)),
    });
    if data.has_sim_widths() {
        info["actgaze"] = json!({
            "task": data.task.to_string(),
            "seed": data.seed,
            "sim": serde_json::to_value(&data.sim).expect("the sim config serializes"),
            "columns": extension_doc(),
        });
    }
    info
}

/// pandas' name for an unnamed index column.
const PANDAS_INDEX: &str = "__index_level_0__";

/// The `huggingface` schema metadata `datasets` writes beside a data file's columns: each
/// column's feature (`Value`, or `List` of a fixed length for a vector).
fn huggingface_features(columns: &[Column]) -> String {
    let dtype = |t: &DataType| match t {
        DataType::Float32 => "float32",
        DataType::Float64 => "float64",
        DataType::Int64 => "int64",
        _ => "string",
    };
    let mut f = Map::new();
    for (name, a) in columns {
        let v = match a.data_type() {
            DataType::FixedSizeList(item, n) => json!({
                "feature": {"dtype": dtype(item.data_type()), "_type": "Value"},
                "length": n,
                "_type": "List",
            }),
            DataType::Struct(_) => json!({"_type": "Image"}),
            t => json!({"dtype": dtype(t), "_type": "Value"}),
        };
        f.insert(name.clone(), v);
    }
    json!({"info": {"features": f}}).to_string()
}

fn chw_frames(hwc: &[u8], side: usize) -> Vec<u8> {
    let plane = side * side;
    let mut out = vec![0u8; hwc.len()];
    for (f, frame) in hwc.chunks_exact(3 * plane).enumerate() {
        for p in 0..plane {
            for c in 0..3 {
                out[f * 3 * plane + c * plane + p] = frame[p * 3 + c];
            }
        }
    }
    out
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).expect("JSON values serialize");
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| LeRobotError::io("create directory", dir, e))?;
    }
    std::fs::write(path, text).map_err(|e| LeRobotError::io("write", path, e))
}
