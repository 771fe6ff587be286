//! The reader: a LeRobot v3.0 dataset on disk as the actgaze [`Dataset`] the trainer uses, with
//! the config's camera, state and action keys, the state and action widths of `info.json`,
//! one instruction per episode (its rows' `task_index` in `meta/tasks.parquet`), frames resized
//! to the config's side (padded or stretched, [`ResizeMode`]), the data and video files each
//! episode's metadata names (however the dataset is split into `chunk-XXX/file-YYY`), and the
//! normalization statistics fitted as for the simulator's own data.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use actgaze_core::config::SimConfig;
use actgaze_core::{NormKind, PixelBox, TaskName};
use actgaze_sim::dataset::fit_norm_stats;
use actgaze_sim::observation::{MAX_BOXES, VIEWS};
use actgaze_sim::{
    ACTION_DIM, CAMERA_NAMES, Dataset, EpisodeRecord, OBJECTS, ObjectBoxes, Phase, Rows, STATE_DIM,
};

use crate::error::{LeRobotError, Result};
use crate::images::decode_frame;
use crate::info::{Info, fill_template};
use crate::table::Table;
use crate::video::{Decoded, Placement, ResizeMode, decode};
use crate::{
    ACTION_KEY, EPISODES_DIR, EXT_GT_BOXES, EXT_GT_COUNT, EXT_OBJECT_BOXES, EXT_PHASE, INFO_PATH,
    STATE_KEY, TASKS_PATH, camera_key,
};

/// Which features of a dataset feed the model, and how the frames are prepared.
///
/// The state and action widths are the dataset's own, taken from `info.json`
/// (`features[state_key].shape = [n]`, `features[action_key].shape = [m]`, any `n, m >= 1`:
/// a 7-DoF arm and gripper, a bimanual robot's 14) and checked against every parquet row; the
/// policy trained on it has those widths ([`Dataset::state_names`], [`Dataset::action_names`]).
/// The simulator's action transforms (the trainer's `policy.action_space = "absolute"` or
/// `"relative"`, built on its `[x, y, z, yaw, opening]` state and `[dx, dy, dz, dyaw, grip]`
/// action) apply only to a dataset of the simulator's widths, 5 and 5
/// ([`Dataset::has_sim_widths`]); the trainer uses any other dataset's actions as recorded. A
/// dataset exported from the simulator (its `info.json` has the `actgaze` block) must have
/// the simulator's widths.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadConfig {
    /// The camera feature (dtype `video`, or `image`: PNG or JPEG bytes in the data files) of
    /// each model view, in [`CAMERA_NAMES`] order (`head`,
    /// `wrist_left`, `wrist_right`), e.g. `observation.images.cam_high` for `head`.
    pub cameras: [String; VIEWS],
    /// The state feature: a float vector, as wide as its `info.json` shape says.
    pub state_key: String,
    /// The action feature: a float vector, as wide as its `info.json` shape says.
    pub action_key: String,
    /// Frames are resized to `image_side x image_side`.
    pub image_side: usize,
    /// How a frame that is not square gets there: padded, keeping its aspect ratio (the
    /// default), or stretched. The ground-truth and object boxes of our own exports move with
    /// their frames ([`crate::video::Placement::map_box`]).
    pub resize: ResizeMode,
    /// The state and action normalization fitted over every frame.
    pub norm: NormKind,
    /// The simulator settings recorded for a dataset that does not carry its own (any dataset
    /// our writer did not produce); `image_side` and `control_hz` are replaced by the side
    /// above and the dataset's fps.
    pub sim: SimConfig,
    /// The task recorded for such a dataset (it names the run; no simulator runs on it).
    pub task: TaskName,
}

impl ReadConfig {
    /// The keys our writer uses (`observation.images.<view>`, `observation.state`, `action`).
    pub fn actgaze(sim: &SimConfig, task: TaskName, norm: NormKind) -> ReadConfig {
        ReadConfig {
            cameras: CAMERA_NAMES.map(camera_key),
            state_key: STATE_KEY.into(),
            action_key: ACTION_KEY.into(),
            image_side: sim.image_side,
            resize: ResizeMode::Pad,
            norm,
            sim: sim.clone(),
            task,
        }
    }
}

/// A LeRobot dataset read into memory.
#[derive(Debug, Clone, PartialEq)]
pub struct LeRobotData {
    /// The demonstrations as the trainer takes them. Without the simulator's extra columns,
    /// the ground-truth and object boxes are empty and every phase is `approach`.
    pub dataset: Dataset,
    /// The dataset's directory.
    pub dir: PathBuf,
    /// `fps` of `info.json`.
    pub fps: f64,
    /// `robot_type` of `info.json`.
    pub robot_type: Option<String>,
    /// Whether the frames carry ground-truth relevance boxes (a dataset our writer produced),
    /// so that S_GT can be computed.
    pub has_gt_boxes: bool,
    /// Whether the dataset was written by actgaze from the simulator (its `actgaze` block).
    pub from_simulator: bool,
    /// Each view's source size (width, height) before resizing.
    pub source_sizes: [(u32, u32); VIEWS],
    /// Every task of `meta/tasks.parquet` by `task_index` (the episodes' instructions are
    /// among them).
    pub tasks: BTreeMap<i64, String>,
}

/// One episode's row in `meta/episodes`.
#[derive(Debug, Clone)]
struct EpisodeMeta {
    index: i64,
    length: usize,
    data_file: (i64, i64),
    /// Per view: (chunk, file, from_timestamp) of a video feature; `None` for an image
    /// feature, whose frames are in the data file.
    videos: Vec<Option<(i64, i64, f64)>>,
    seed: Option<u64>,
    success: Option<bool>,
}

/// Each episode's rows by its index, with the data file they are in.
type RowsByEpisode = BTreeMap<i64, (PathBuf, EpisodeRows)>;

/// The frame rows of one episode.
#[derive(Debug, Clone, Default)]
struct EpisodeRows {
    timestamp: Vec<f64>,
    frame_index: Vec<i64>,
    task_index: Vec<i64>,
    /// Row-major, `[rows, state width]`.
    state: Vec<f32>,
    /// Row-major, `[rows, action width]`.
    action: Vec<f32>,
    phase: Vec<Phase>,
    gt_boxes: Vec<[Vec<PixelBox>; VIEWS]>,
    object_boxes: Vec<ObjectBoxes>,
    /// Per view of an image feature: the frames, `[rows, 3, side, side]`, and the first
    /// frame's placement.
    images: BTreeMap<usize, (Vec<u8>, Placement)>,
}

fn sorted_parquet(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let chunks = std::fs::read_dir(dir).map_err(|e| LeRobotError::io("list", dir, e))?;
    for c in chunks.flatten() {
        if !c.path().is_dir() {
            continue;
        }
        let files =
            std::fs::read_dir(c.path()).map_err(|e| LeRobotError::io("list", c.path(), e))?;
        for f in files.flatten() {
            if f.path().extension().is_some_and(|x| x == "parquet") {
                out.push(f.path());
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(LeRobotError::io(
            "find parquet files in",
            dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no chunk-*/file-*.parquet"),
        ));
    }
    Ok(out)
}

/// Reads the tasks: `task_index` and the task string (pandas' index column).
fn read_tasks(root: &Path) -> Result<BTreeMap<i64, String>> {
    let path = root.join(TASKS_PATH);
    let t = Table::read(&path)?;
    let index_col = t
        .schema
        .metadata()
        .get("pandas")
        .and_then(|m| serde_json::from_str::<serde_json::Value>(m).ok())
        .and_then(|m| m["index_columns"][0].as_str().map(str::to_string));
    let name = [
        index_col.as_deref(),
        Some("task"),
        Some("__index_level_0__"),
    ]
    .into_iter()
    .flatten()
    .find(|n| t.has(n))
    .ok_or_else(|| {
        LeRobotError::field(
            &path,
            "task",
            format!("no task string column (the file has {:?})", t.names()),
        )
    })?
    .to_string();
    let idx = t.i64s("task_index")?;
    let text = t.strings(&name)?;
    Ok(idx.into_iter().zip(text).collect())
}

fn read_episodes(
    root: &Path,
    info: &Info,
    cfg: &ReadConfig,
    image_views: &BTreeSet<usize>,
) -> Result<Vec<EpisodeMeta>> {
    let mut out = Vec::new();
    for path in sorted_parquet(&root.join(EPISODES_DIR))? {
        let t = Table::read(&path)?;
        let index = t.i64s("episode_index")?;
        let length = t.i64s("length")?;
        let chunk = t.i64s("data/chunk_index")?;
        let file = t.i64s("data/file_index")?;
        let mut videos = Vec::new();
        for (v, key) in cfg.cameras.iter().enumerate() {
            if image_views.contains(&v) {
                videos.push(None);
                continue;
            }
            let c = t.i64s(&format!("videos/{key}/chunk_index"))?;
            let f = t.i64s(&format!("videos/{key}/file_index"))?;
            let s = t.f64s(&format!("videos/{key}/from_timestamp"))?;
            videos.push(Some((c, f, s)));
        }
        let seed = if t.has("actgaze/seed") && info.actgaze.is_some() {
            Some(t.i64s("actgaze/seed")?)
        } else {
            None
        };
        let success = if t.has("actgaze/success") && info.actgaze.is_some() {
            Some(t.i64s("actgaze/success")?)
        } else {
            None
        };
        for i in 0..t.rows() {
            if length[i] <= 0 {
                return Err(LeRobotError::field(
                    &path,
                    "length",
                    format!("episode {} has length {}", index[i], length[i]),
                ));
            }
            out.push(EpisodeMeta {
                index: index[i],
                length: length[i] as usize,
                data_file: (chunk[i], file[i]),
                videos: videos
                    .iter()
                    .map(|cols| cols.as_ref().map(|(c, f, s)| (c[i], f[i], s[i])))
                    .collect(),
                seed: seed.as_ref().map(|s| s[i] as u64),
                success: success.as_ref().map(|s| s[i] != 0),
            });
        }
    }
    out.sort_by_key(|e| e.index);
    if let Some(w) = out.windows(2).find(|w| w[0].index == w[1].index) {
        return Err(LeRobotError::field(
            root.join(EPISODES_DIR),
            "episode_index",
            format!(
                "episode {} is listed twice (its files may be split, but each episode once)",
                w[0].index
            ),
        ));
    }
    Ok(out)
}

fn boxes_from(values: &[f32]) -> Option<PixelBox> {
    (values[0] >= 0.0).then(|| PixelBox {
        x0: values[0],
        y0: values[1],
        x1: values[2],
        y1: values[3],
    })
}

/// Reads one data file's rows, grouped by episode index (each episode's rows from one file,
/// which `out` records), with states and actions `widths` wide and the boxes (of our own
/// exports) in the pixels of the stored frames.
fn read_data_file(
    path: &Path,
    cfg: &ReadConfig,
    (state_dim, action_dim): (usize, usize),
    (with_ext, image_views): (bool, &BTreeSet<usize>),
    out: &mut RowsByEpisode,
) -> Result<()> {
    let t = Table::read(path)?;
    let images = image_views
        .iter()
        .map(|&v| Ok((v, t.image_bytes(&cfg.cameras[v])?)))
        .collect::<Result<Vec<_>>>()?;
    let n = t.rows();
    let episode = t.i64s("episode_index")?;
    let frame_index = t.i64s("frame_index")?;
    let timestamp = t.f64s("timestamp")?;
    let task_index = t.i64s("task_index")?;
    // Present and integer, as LeRobot requires; the trainer indexes frames by episode.
    t.i64s("index")?;
    let state = t.f32_rows(&cfg.state_key, state_dim)?;
    let action = t.f32_rows(&cfg.action_key, action_dim)?;
    let ext = if with_ext {
        Some((
            t.i64s(EXT_PHASE)?,
            t.i64_rows(EXT_GT_COUNT, VIEWS)?,
            t.f32_rows(EXT_GT_BOXES, VIEWS * MAX_BOXES * 4)?,
            t.f32_rows(EXT_OBJECT_BOXES, VIEWS * OBJECTS * 4)?,
        ))
    } else {
        None
    };
    for i in 0..n {
        let (file, rows) = out
            .entry(episode[i])
            .or_insert_with(|| (path.to_path_buf(), EpisodeRows::default()));
        if file != path {
            return Err(LeRobotError::field(
                path,
                "episode_index",
                format!(
                    "rows of episode {} here and in {} (an episode lies in one data file)",
                    episode[i],
                    file.display()
                ),
            ));
        }
        rows.timestamp.push(timestamp[i]);
        rows.frame_index.push(frame_index[i]);
        rows.task_index.push(task_index[i]);
        rows.state
            .extend_from_slice(&state[i * state_dim..(i + 1) * state_dim]);
        rows.action
            .extend_from_slice(&action[i * action_dim..(i + 1) * action_dim]);
        for (v, encoded) in &images {
            let key = &cfg.cameras[*v];
            let frame = decode_frame(
                &encoded[i],
                cfg.image_side,
                cfg.resize,
                (path, key.as_str(), i),
            )?;
            let (frames, _) = rows
                .images
                .entry(*v)
                .or_insert_with(|| (Vec::new(), frame.placement));
            frames.extend_from_slice(&frame.chw);
        }
        match &ext {
            Some((phase, count, gt, obj)) => {
                let p = u8::try_from(phase[i]).ok().and_then(Phase::from_index);
                let p = p.ok_or_else(|| {
                    LeRobotError::field(
                        path,
                        EXT_PHASE,
                        format!("row {i}: {} is no phase", phase[i]),
                    )
                })?;
                rows.phase.push(p);
                let gt_row: [Vec<PixelBox>; VIEWS] = std::array::from_fn(|v| {
                    let k = (count[i * VIEWS + v].clamp(0, MAX_BOXES as i64)) as usize;
                    (0..k)
                        .filter_map(|j| {
                            let o = ((i * VIEWS + v) * MAX_BOXES + j) * 4;
                            boxes_from(&gt[o..o + 4])
                        })
                        .collect()
                });
                rows.gt_boxes.push(gt_row);
                let obj_row: ObjectBoxes = std::array::from_fn(|v| {
                    std::array::from_fn(|j| {
                        let o = ((i * VIEWS + v) * OBJECTS + j) * 4;
                        boxes_from(&obj[o..o + 4])
                    })
                });
                rows.object_boxes.push(obj_row);
            }
            None => {
                rows.phase.push(Phase::Approach);
                rows.gt_boxes.push(std::array::from_fn(|_| Vec::new()));
            }
        }
    }
    Ok(())
}

/// Reads the LeRobot v3.0 dataset in `dir`.
///
/// Order of checks: `info.json` (version first, then its keys), the camera keys against its
/// camera features (video or image, which may be mixed; `video_path` is needed only for a
/// video camera), the state and action features (a float dtype and a one-dimensional,
/// non-empty shape `[n]`: the width), the tasks, the episodes' metadata (every file under
/// `meta/episodes/`, each episode once), the data files the episodes name (column types, and
/// every state and action row as wide as `info.json` says, and each image camera's frames
/// decoded from them, [`crate::images`]), then each video camera's video files the
/// episodes name, and per episode its rows (count, `frame_index`, one `task_index` that
/// `meta/tasks.parquet` lists) and its frames, each located at the episode's `from_timestamp`
/// in its own video file plus the frame's `timestamp`.
///
/// The dataset's [`Dataset::instruction`] is the task of the lowest `task_index`; every
/// episode carries its own ([`actgaze_sim::EpisodeRecord::instruction`]).
///
/// # Errors
/// [`LeRobotError`] naming the file and the field of the first problem.
pub fn read_dataset(dir: &Path, cfg: &ReadConfig) -> Result<LeRobotData> {
    let schema = Schema::read(dir, cfg)?;
    let tasks = read_tasks(dir)?;
    let (_, instruction) = tasks
        .first_key_value()
        .ok_or_else(|| LeRobotError::field(dir.join(TASKS_PATH), "task_index", "no tasks"))?;
    let instruction = instruction.clone();
    let episodes = read_episodes(dir, &schema.info, cfg, &schema.image_views)?;
    if episodes.is_empty() {
        return Err(LeRobotError::field(
            dir.join(EPISODES_DIR),
            "episode_index",
            "no episodes",
        ));
    }
    let mut rows = read_data_files(dir, &schema, cfg, &episodes)?;
    let decoded = decode_videos(dir, &schema.video_template, cfg, &episodes)?;
    let source_sizes = source_sizes(&decoded, &rows);

    let (state_dim, action_dim) = schema.widths;
    let mut records = Vec::with_capacity(episodes.len());
    for e in &episodes {
        let (c, f) = e.data_file;
        let data_path = dir.join(fill_template(&schema.info.data_path, "", c, f));
        let mut r = take_episode_rows(&mut rows, e, &data_path)?;
        let episode_instruction = episode_task(&r.task_index, &tasks, &data_path, e.index)?;
        let (images, placements) =
            episode_frames(e, &r, &decoded, schema.info.fps, &data_path, cfg)?;
        place_boxes(&mut r, &placements);
        records.push(EpisodeRecord {
            seed: e.seed.unwrap_or(e.index as u64),
            instruction: episode_instruction,
            success: e.success.unwrap_or(true),
            images,
            states: Rows::from_flat(state_dim, r.state)?,
            actions: Rows::from_flat(action_dim, r.action)?,
            phases: r.phase,
            gt_boxes: r.gt_boxes,
            object_boxes: r.object_boxes,
        });
    }
    let norm_stats = fit_norm_stats(&records, cfg.norm)?;
    let from_simulator = schema.info.actgaze.is_some();
    Ok(LeRobotData {
        dataset: Dataset {
            task: schema.task,
            instruction,
            state_names: schema.state_names,
            action_names: schema.action_names,
            seed: schema.seed,
            sim: schema.sim,
            norm_stats,
            episodes: records,
            episodes_per_shard: 10,
        },
        dir: dir.to_path_buf(),
        fps: schema.info.fps,
        robot_type: schema.info.robot_type,
        has_gt_boxes: schema.with_ext,
        from_simulator,
        source_sizes,
        tasks,
    })
}

/// What a dataset's `info.json` says its files hold, checked against the config: the views
/// that are image features, the state and action widths and names, whether the simulator's
/// extra columns are there, and the task, simulator settings and seed the dataset records.
#[derive(Debug, Clone)]
struct Schema {
    /// `info.json` as read.
    info: Info,
    /// The views whose camera is an image feature (its frames in the data files); the
    /// others are video features.
    image_views: BTreeSet<usize>,
    /// `video_path` of `info.json`; empty when every camera is an image feature.
    video_template: String,
    /// The state and action widths.
    widths: (usize, usize),
    /// A name per state value.
    state_names: Vec<String>,
    /// A name per action value.
    action_names: Vec<String>,
    /// Whether the simulator's extra columns ([`EXT_PHASE`] and the others) are read.
    with_ext: bool,
    /// The task the dataset records.
    task: TaskName,
    /// The simulator settings the dataset records, at the config's image side.
    sim: SimConfig,
    /// The seed the dataset records (0 for a foreign dataset).
    seed: u64,
}

impl Schema {
    /// Reads `dir`'s `info.json` and checks, in this order, the camera keys, `video_path`,
    /// the state and action features and the `actgaze` block against `cfg`.
    fn read(dir: &Path, cfg: &ReadConfig) -> Result<Schema> {
        let info = Info::read(&dir.join(INFO_PATH))?;
        let image_views = image_views(&info, cfg)?;
        let video_template = match info.video_path.clone() {
            Some(template) => template,
            // Only image features: no video file is read.
            None if image_views.len() == VIEWS => String::new(),
            None => {
                return Err(LeRobotError::MissingKey {
                    path: info.path.clone(),
                    key: "video_path".into(),
                });
            }
        };
        let widths = widths(&info, cfg)?;
        let state_names = info
            .feature(&cfg.state_key)?
            .vector_names(&cfg.state_key, widths.0);
        let action_names = info
            .feature(&cfg.action_key)?
            .vector_names(&cfg.action_key, widths.1);
        let with_ext = info.actgaze.is_some()
            && [EXT_PHASE, EXT_GT_COUNT, EXT_GT_BOXES, EXT_OBJECT_BOXES]
                .iter()
                .all(|k| info.features.contains_key(*k));
        let (task, mut sim, seed) = recorded_run(&info, cfg)?;
        sim.image_side = cfg.image_side;
        Ok(Schema {
            info,
            image_views,
            video_template,
            widths,
            state_names,
            action_names,
            with_ext,
            task,
            sim,
            seed,
        })
    }
}

/// The views whose camera key is an image feature of `info`, after checking that every
/// camera key of `cfg` is a video or an image feature.
fn image_views(info: &Info, cfg: &ReadConfig) -> Result<BTreeSet<usize>> {
    let (videos, images) = (info.video_keys(), info.image_keys());
    for (view, key) in CAMERA_NAMES.iter().zip(&cfg.cameras) {
        if !videos.contains(key) && !images.contains(key) {
            let kinds = [(&videos, "video"), (&images, "image")];
            let mut available: Vec<String> = kinds
                .iter()
                .flat_map(|(keys, kind)| keys.iter().map(move |k| format!("{k} ({kind})")))
                .collect();
            available.sort();
            return Err(LeRobotError::Camera {
                path: info.path.clone(),
                key: key.clone(),
                view: view.to_string(),
                available,
            });
        }
    }
    Ok((0..VIEWS)
        .filter(|&v| images.contains(&cfg.cameras[v]))
        .collect())
}

/// The widths of the state and action features, which a dataset exported from the simulator
/// (its `actgaze` block) must have at the simulator's.
fn widths(info: &Info, cfg: &ReadConfig) -> Result<(usize, usize)> {
    let state_dim = info.vector_width(&cfg.state_key)?;
    let action_dim = info.vector_width(&cfg.action_key)?;
    if info.actgaze.is_some() {
        // The simulator's export: its closed-loop evaluation needs the simulator's widths.
        for (key, width, dim) in [
            (&cfg.state_key, state_dim, STATE_DIM),
            (&cfg.action_key, action_dim, ACTION_DIM),
        ] {
            if width != dim {
                return Err(LeRobotError::field(
                    &info.path,
                    format!("features.{key}.shape"),
                    format!(
                        "[{width}] in a dataset exported from the simulator (its `actgaze` \
                         block), whose states and actions are {dim} wide"
                    ),
                ));
            }
        }
    }
    Ok((state_dim, action_dim))
}

/// The task, simulator settings and seed of the `actgaze` block, or for a dataset without
/// one the config's task and simulator at the dataset's fps, and seed 0.
fn recorded_run(info: &Info, cfg: &ReadConfig) -> Result<(TaskName, SimConfig, u64)> {
    let Some(block) = info.actgaze.as_ref() else {
        let mut sim = cfg.sim.clone();
        sim.control_hz = info.fps as f32;
        return Ok((cfg.task, sim, 0));
    };
    let path = &info.path;
    let task: TaskName = serde_json::from_value(block["task"].clone())
        .map_err(|e| LeRobotError::field(path, "actgaze.task", e.to_string()))?;
    let sim: SimConfig = serde_json::from_value(block["sim"].clone())
        .map_err(|e| LeRobotError::field(path, "actgaze.sim", e.to_string()))?;
    let seed = block["seed"]
        .as_u64()
        .ok_or_else(|| LeRobotError::field(path, "actgaze.seed", "expected an integer"))?;
    Ok((task, sim, seed))
}

/// Reads every data file the `episodes` name, once each.
fn read_data_files(
    dir: &Path,
    schema: &Schema,
    cfg: &ReadConfig,
    episodes: &[EpisodeMeta],
) -> Result<RowsByEpisode> {
    let files: BTreeSet<(i64, i64)> = episodes.iter().map(|e| e.data_file).collect();
    let mut rows = RowsByEpisode::new();
    for (c, f) in &files {
        let path = dir.join(fill_template(&schema.info.data_path, "", *c, *f));
        read_data_file(
            &path,
            cfg,
            schema.widths,
            (schema.with_ext, &schema.image_views),
            &mut rows,
        )?;
    }
    Ok(rows)
}

/// The video files decoded, by (view, chunk, file), each with its path.
type Decodes = BTreeMap<(usize, i64, i64), (PathBuf, Decoded)>;

/// Decodes each video camera's files that the `episodes` name, once each, at the config's side
/// and resize mode.
fn decode_videos(
    dir: &Path,
    video_template: &str,
    cfg: &ReadConfig,
    episodes: &[EpisodeMeta],
) -> Result<Decodes> {
    let mut decoded = Decodes::new();
    for e in episodes {
        for (v, video) in e.videos.iter().enumerate() {
            let Some((c, f, _)) = video else { continue };
            if let std::collections::btree_map::Entry::Vacant(slot) = decoded.entry((v, *c, *f)) {
                let path = dir.join(fill_template(video_template, &cfg.cameras[v], *c, *f));
                let d = decode(&path, cfg.image_side, cfg.resize)?;
                slot.insert((path, d));
            }
        }
    }
    Ok(decoded)
}

/// Each view's source size: its video stream's, or its image feature's first frame's.
fn source_sizes(decoded: &Decodes, rows: &RowsByEpisode) -> [(u32, u32); VIEWS] {
    let mut source_sizes = [(0u32, 0u32); VIEWS];
    for ((v, _, _), (_, d)) in decoded {
        source_sizes[*v] = d.source_size;
    }
    for (_, r) in rows.values() {
        for (v, (_, placement)) in &r.images {
            source_sizes[*v] = placement.source;
        }
    }
    source_sizes
}

/// Takes episode `e`'s rows out of `rows`, checking that they come from the data file
/// `data_path` its metadata names, that there are `length` of them, and that their
/// `frame_index` counts from 0.
fn take_episode_rows(
    rows: &mut RowsByEpisode,
    e: &EpisodeMeta,
    data_path: &Path,
) -> Result<EpisodeRows> {
    let (file, r) = rows.remove(&e.index).ok_or_else(|| {
        LeRobotError::field(
            data_path,
            "episode_index",
            format!(
                "no rows of episode {} (meta/episodes names this file)",
                e.index
            ),
        )
    })?;
    if file != data_path {
        return Err(LeRobotError::field(
            data_path,
            "episode_index",
            format!(
                "no rows of episode {} (meta/episodes names this file); they are in {}",
                e.index,
                file.display()
            ),
        ));
    }
    if r.timestamp.len() != e.length {
        return Err(LeRobotError::field(
            data_path,
            "episode_index",
            format!(
                "episode {} has {} rows, meta/episodes says length {}",
                e.index,
                r.timestamp.len(),
                e.length
            ),
        ));
    }
    if let Some(t) = r
        .frame_index
        .iter()
        .enumerate()
        .find(|(t, f)| **f != *t as i64)
    {
        return Err(LeRobotError::field(
            data_path,
            "frame_index",
            format!(
                "episode {} row {}: frame_index {}, expected {}",
                e.index, t.0, t.1, t.0
            ),
        ));
    }
    Ok(r)
}

/// Episode `e`'s frames, `[length, VIEWS, 3, side, side]`, and each view's placement: an image
/// view's from its rows `r`, a video view's from its decoded file, each frame found at the
/// episode's `from_timestamp` plus its own `timestamp` (within 0.4 frames at `fps`).
fn episode_frames(
    e: &EpisodeMeta,
    r: &EpisodeRows,
    decoded: &Decodes,
    fps: f64,
    data_path: &Path,
    cfg: &ReadConfig,
) -> Result<(Vec<u8>, Vec<Placement>)> {
    let tolerance = 0.4 / fps;
    let side = cfg.image_side;
    let plane = 3 * side * side;
    let mut images = vec![0u8; e.length * VIEWS * plane];
    let mut placements = Vec::with_capacity(VIEWS);
    for (v, video) in e.videos.iter().enumerate() {
        let Some((c, f, from_ts)) = video else {
            let (frames, placement) = r
                .images
                .get(&v)
                .ok_or_else(|| LeRobotError::field(data_path, &cfg.cameras[v], "no image rows"))?;
            placements.push(*placement);
            for t in 0..e.length {
                let o = (t * VIEWS + v) * plane;
                images[o..o + plane].copy_from_slice(&frames[t * plane..(t + 1) * plane]);
            }
            continue;
        };
        let (path, d) = &decoded[&(v, *c, *f)];
        placements.push(d.placement);
        for (t, ts) in r.timestamp.iter().enumerate() {
            let time = from_ts + ts;
            let frame = d
                .frame_at(time, tolerance)
                .ok_or_else(|| LeRobotError::Timestamp {
                    path: path.clone(),
                    episode: e.index,
                    frame: t,
                    timestamp: time,
                    first: d.times.first().copied().unwrap_or(0.0),
                    last: d.times.last().copied().unwrap_or(0.0),
                })?;
            let o = (t * VIEWS + v) * plane;
            images[o..o + plane].copy_from_slice(frame);
        }
    }
    Ok((images, placements))
}

/// Moves the ground-truth and object boxes of `r`, in the stored frames' pixels, as each
/// view's frames moved ([`Placement::map_box`]).
fn place_boxes(r: &mut EpisodeRows, placements: &[Placement]) {
    for frame in &mut r.gt_boxes {
        for (v, boxes) in frame.iter_mut().enumerate() {
            for b in boxes {
                *b = placements[v].map_box(*b);
            }
        }
    }
    for frame in &mut r.object_boxes {
        for (v, slots) in frame.iter_mut().enumerate() {
            for b in slots.iter_mut().flatten() {
                *b = placements[v].map_box(*b);
            }
        }
    }
}

/// The one instruction of an episode whose rows carry `task_index`: every row the same task,
/// which `meta/tasks.parquet` lists.
fn episode_task(
    task_index: &[i64],
    tasks: &BTreeMap<i64, String>,
    data_path: &Path,
    episode: i64,
) -> Result<String> {
    let used: BTreeSet<i64> = task_index.iter().copied().collect();
    if used.len() > 1 {
        return Err(LeRobotError::field(
            data_path,
            "task_index",
            format!(
                "episode {episode} uses {} tasks ({used:?}); actgaze trains on one instruction \
                 per episode",
                used.len()
            ),
        ));
    }
    let ti = used.first().copied().ok_or_else(|| {
        LeRobotError::field(
            data_path,
            "task_index",
            format!("episode {episode} has no rows"),
        )
    })?;
    tasks.get(&ti).cloned().ok_or_else(|| {
        LeRobotError::field(
            data_path,
            "task_index",
            format!("episode {episode}: task_index {ti} is not in meta/tasks.parquet"),
        )
    })
}
