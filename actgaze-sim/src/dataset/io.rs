//! The on-disk dataset format: `manifest.json` plus shards `shard-00000.safetensors`, ...
//!
//! Each shard holds, for each of its episodes `ep{index:06}`, the tensors
//! `.images` u8 `[T, 3, 3, side, side]`, `.state` f32 `[T, S]`, `.action` f32 `[T, A]` (`S` and
//! `A` the lengths of the manifest's `state_names` and `action_names`: 5 and 5 for the
//! simulator's demonstrations, a foreign dataset's own widths otherwise),
//! `.phase` u8 `[T]` (index into [`Phase::ALL`]), `.gt_count` u8 `[T, 3]`, `.gt_boxes` f32
//! `[T, 3, MAX_BOXES, 4]` (`x0, y0, x1, y1`; unused slots are zero), and the object-level
//! boxes ([`crate::objects`]): `.object_visible` u8 `[T, 3, OBJECTS = 2]` (0 or 1)
//! and `.object_boxes` f32 `[T, 3, 2, 4]` (`x0, y0, x1, y1` in pixels; zero where not visible),
//! the manipulated object first. The manifest records the format version, task, counts, shapes,
//! camera names, fps, the state and action names (so their widths), state/action statistics,
//! the sim config, per shard its size and SHA-256, and per episode its seed, steps, outcome and,
//! only where it is not the manifest's, its instruction (a dataset of several tasks; a dataset
//! of one is written byte for byte as before episodes had their own). Every file is written
//! atomically and the manifest last (an older manifest is removed first), so an interrupted
//! write never leaves a dataset that reads as valid.
//!
//! Versions: this crate writes and reads [`FORMAT_VERSION`] = 2 only. A manifest of any other
//! version is refused with [`SimError::FormatVersion`], naming the manifest; a dataset written by
//! an older version of actgaze must be regenerated.

use std::collections::HashMap;
use std::path::Path;

use actgaze_core::config::SimConfig;
use actgaze_core::io::IoContext;
use actgaze_core::run::{atomic_write, read_json, sha256_hex, write_json};
use actgaze_core::{NormStats, PixelBox, TaskName};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use super::{Dataset, EpisodeRecord, Rows};
use crate::error::{Result, SimError};
use crate::objects::{OBJECTS, ObjectBoxes};
use crate::observation::{CAMERA_NAMES, MAX_BOXES, Phase, VIEWS};

/// The format version this crate writes, and the only one it reads.
pub const FORMAT_VERSION: u32 = 2;
/// The manifest's file name.
pub const MANIFEST: &str = "manifest.json";

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The task.
    pub task: TaskName,
    /// Its instruction.
    pub instruction: String,
    /// Number of episodes.
    pub episodes: usize,
    /// Number of frames over all episodes.
    pub frames: usize,
    /// Image side in pixels.
    pub image_side: usize,
    /// The camera views in image order.
    pub camera_names: Vec<String>,
    /// Frames per second (control frequency).
    pub fps: f32,
    /// The state's dimension names; their number is the width of every `.state` row.
    pub state_names: Vec<String>,
    /// The action's dimension names; their number is the width of every `.action` row.
    pub action_names: Vec<String>,
    /// Most ground-truth boxes per view and frame.
    pub max_boxes: usize,
    /// Tensor shapes per episode, with `T` for its number of steps.
    pub shapes: HashMap<String, String>,
    /// The dataset seed.
    pub seed: u64,
    /// The simulator settings.
    pub sim: SimConfig,
    /// Per-dimension state and action statistics (over all frames).
    pub norm_stats: NormStats,
    /// The shards.
    pub shards: Vec<ShardEntry>,
}

/// One shard file of the manifest.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardEntry {
    /// File name inside the dataset directory.
    pub file: String,
    /// Size in bytes.
    pub bytes: u64,
    /// SHA-256 of the file, lowercase hex.
    pub sha256: String,
    /// The episodes it holds.
    pub episodes: Vec<EpisodeEntry>,
}

/// One episode of a shard.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeEntry {
    /// Index of the episode in the dataset.
    pub index: usize,
    /// Episode seed.
    pub seed: u64,
    /// Number of steps `T`.
    pub steps: usize,
    /// Whether the expert succeeded.
    pub success: bool,
    /// The episode's instruction, where it is not the manifest's `instruction` (a dataset of
    /// several tasks); absent, and not written, otherwise, so a dataset of one instruction is
    /// written as before this field existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction: Option<String>,
}

fn f32_bytes(values: impl Iterator<Item = f32>) -> Vec<u8> {
    values.flat_map(f32::to_le_bytes).collect()
}

fn shapes(state_dim: usize, action_dim: usize) -> HashMap<String, String> {
    [
        ("images", "u8 [T, 3, 3, side, side]".to_string()),
        ("state", format!("f32 [T, {state_dim}]")),
        ("action", format!("f32 [T, {action_dim}]")),
        ("phase", "u8 [T]".into()),
        ("gt_count", "u8 [T, 3]".into()),
        ("gt_boxes", "f32 [T, 3, 2, 4]".into()),
        ("object_visible", "u8 [T, 3, 2]".into()),
        ("object_boxes", "f32 [T, 3, 2, 4]".into()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The safetensors bytes of one shard.
fn encode_shard(
    first: usize,
    episodes: &[EpisodeRecord],
    side: usize,
) -> std::result::Result<Vec<u8>, safetensors::SafeTensorError> {
    let mut buffers: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, e) in episodes.iter().enumerate() {
        let name = format!("ep{:06}", first + i);
        let t = e.len();
        let mut counts = Vec::with_capacity(t * VIEWS);
        let mut boxes = vec![0.0f32; t * VIEWS * MAX_BOXES * 4];
        for (s, views) in e.gt_boxes.iter().enumerate() {
            for (v, bs) in views.iter().enumerate() {
                counts.push(bs.len().min(MAX_BOXES) as u8);
                for (k, b) in bs.iter().take(MAX_BOXES).enumerate() {
                    let o = ((s * VIEWS + v) * MAX_BOXES + k) * 4;
                    boxes[o..o + 4].copy_from_slice(&[b.x0, b.y0, b.x1, b.y1]);
                }
            }
        }
        buffers.push((
            format!("{name}.images"),
            Dtype::U8,
            vec![t, VIEWS, 3, side, side],
            e.images.clone(),
        ));
        buffers.push((
            format!("{name}.state"),
            Dtype::F32,
            vec![t, e.states.width()],
            f32_bytes(e.states.as_flat().iter().copied()),
        ));
        buffers.push((
            format!("{name}.action"),
            Dtype::F32,
            vec![t, e.actions.width()],
            f32_bytes(e.actions.as_flat().iter().copied()),
        ));
        buffers.push((
            format!("{name}.phase"),
            Dtype::U8,
            vec![t],
            e.phases.iter().map(|p| p.index()).collect(),
        ));
        buffers.push((
            format!("{name}.gt_count"),
            Dtype::U8,
            vec![t, VIEWS],
            counts,
        ));
        buffers.push((
            format!("{name}.gt_boxes"),
            Dtype::F32,
            vec![t, VIEWS, MAX_BOXES, 4],
            f32_bytes(boxes.into_iter()),
        ));
        let slots = || e.object_boxes.iter().flatten().flatten();
        buffers.push((
            format!("{name}.object_visible"),
            Dtype::U8,
            vec![t, VIEWS, OBJECTS],
            slots().map(|b| u8::from(b.is_some())).collect(),
        ));
        buffers.push((
            format!("{name}.object_boxes"),
            Dtype::F32,
            vec![t, VIEWS, OBJECTS, 4],
            f32_bytes(slots().flat_map(|b| match b {
                Some(b) => [b.x0, b.y0, b.x1, b.y1],
                None => [0.0; 4],
            })),
        ));
    }
    let views: Vec<(String, TensorView<'_>)> = buffers
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<std::result::Result<_, _>>()?;
    safetensors::serialize(views, None)
}

impl Dataset {
    /// Writes the dataset into `dir` (created if needed) in format [`FORMAT_VERSION`] and returns
    /// its manifest.
    ///
    /// # Errors
    /// [`SimError::InvalidArgument`] when an episode has no object boxes (it was read from a
    /// LeRobot dataset that has none, or built without them) or states or actions of another
    /// width than [`Dataset::state_names`] and [`Dataset::action_names`] say; [`SimError::Io`] /
    /// [`SimError::Core`] naming the file on I/O failure.
    pub fn write(&self, dir: &Path) -> Result<Manifest> {
        let widths = (self.state_dim(), self.action_dim());
        if let Some(i) = self
            .episodes
            .iter()
            .position(|e| (e.states.width(), e.actions.width()) != widths)
        {
            let e = &self.episodes[i];
            return Err(SimError::invalid(
                "episodes",
                format!(
                    "episode {i} has states {} and actions {} wide, the dataset's names say {} \
                     and {}",
                    e.states.width(),
                    e.actions.width(),
                    widths.0,
                    widths.1
                ),
            ));
        }
        if let Some(i) = self.episodes.iter().position(|e| !e.has_object_boxes()) {
            return Err(SimError::invalid(
                "episodes",
                format!(
                    "episode {i} has no object boxes (read from a LeRobot dataset without \
                     them?); format {FORMAT_VERSION} needs them, one per step"
                ),
            ));
        }
        actgaze_core::io::create_dir_all(dir)?;
        let manifest_path = dir.join(MANIFEST);
        if manifest_path.exists() {
            std::fs::remove_file(&manifest_path).io("remove", &manifest_path)?;
        }
        let side = self.image_side();
        let per = self.episodes_per_shard.max(1);
        let mut shards = Vec::new();
        for (s, chunk) in self.episodes.chunks(per).enumerate() {
            let file = format!("shard-{s:05}.safetensors");
            let path = dir.join(&file);
            let bytes = encode_shard(s * per, chunk, side)
                .map_err(|e| SimError::corrupt(&path, "safetensors", e.to_string()))?;
            atomic_write(&path, &bytes)?;
            shards.push(ShardEntry {
                file,
                bytes: bytes.len() as u64,
                sha256: sha256_hex(&bytes),
                episodes: chunk
                    .iter()
                    .enumerate()
                    .map(|(i, e)| EpisodeEntry {
                        index: s * per + i,
                        seed: e.seed,
                        steps: e.len(),
                        success: e.success,
                        instruction: (e.instruction != self.instruction)
                            .then(|| e.instruction.clone()),
                    })
                    .collect(),
            });
        }
        let manifest = Manifest {
            format_version: FORMAT_VERSION,
            task: self.task,
            instruction: self.instruction.clone(),
            episodes: self.episodes.len(),
            frames: self.frames(),
            image_side: side,
            camera_names: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
            fps: self.fps(),
            state_names: self.state_names.clone(),
            action_names: self.action_names.clone(),
            max_boxes: MAX_BOXES,
            shapes: shapes(widths.0, widths.1),
            seed: self.seed,
            sim: self.sim.clone(),
            norm_stats: self.norm_stats.clone(),
            shards,
        };
        write_json(&manifest_path, &manifest)?;
        Ok(manifest)
    }

    /// Reads and validates the dataset in `dir`: format version, camera names, the state and
    /// action widths (the number of their names, at least one each), every
    /// shard's size and SHA-256, every tensor's dtype and shape, the object boxes' flags and
    /// extents, and the episode and frame counts. Only format [`FORMAT_VERSION`] reads.
    ///
    /// # Errors
    /// [`SimError::Corrupt`] naming the file and field of the first mismatch,
    /// [`SimError::FormatVersion`] naming the manifest when it is of another format version (a
    /// dataset of an older one must be regenerated), or I/O and JSON errors naming the file.
    pub fn read(dir: &Path) -> Result<Dataset> {
        let mpath = dir.join(MANIFEST);
        let m: Manifest = read_json(&mpath)?;
        if m.format_version != FORMAT_VERSION {
            return Err(SimError::FormatVersion {
                path: mpath,
                found: m.format_version,
                expected: FORMAT_VERSION,
            });
        }
        check_manifest(&m, &mpath)?;
        let (state_dim, action_dim) = (m.state_names.len(), m.action_names.len());
        let side = m.image_side;
        let mut episodes = Vec::with_capacity(m.episodes);
        for shard in &m.shards {
            let (path, bytes) = read_shard(dir, &mpath, shard)?;
            let st = SafeTensors::deserialize(&bytes)
                .map_err(|e| SimError::corrupt(&path, "safetensors", e.to_string()))?;
            for entry in &shard.episodes {
                if entry.index != episodes.len() {
                    return Err(SimError::corrupt(
                        &mpath,
                        "shards.episodes.index",
                        format!("{}, expected {}", entry.index, episodes.len()),
                    ));
                }
                let widths = (state_dim, action_dim);
                let instruction = entry.instruction.as_ref().unwrap_or(&m.instruction);
                episodes.push(read_episode(
                    &st,
                    &path,
                    (entry, instruction),
                    side,
                    widths,
                )?);
            }
        }
        let frames: usize = episodes.iter().map(EpisodeRecord::len).sum();
        expect(
            &mpath,
            "episodes",
            episodes.len() == m.episodes,
            format!("{}, the shards hold {}", m.episodes, episodes.len()),
        )?;
        expect(
            &mpath,
            "frames",
            frames == m.frames,
            format!("{}, the shards hold {frames}", m.frames),
        )?;
        Ok(Dataset {
            task: m.task,
            instruction: m.instruction,
            state_names: m.state_names,
            action_names: m.action_names,
            seed: m.seed,
            sim: m.sim,
            norm_stats: m.norm_stats,
            episodes,
            episodes_per_shard: m
                .shards
                .first()
                .map(|s| s.episodes.len())
                .unwrap_or(1)
                .max(1),
        })
    }
}

/// `Err(Corrupt)` naming `path` and `field` unless `ok`.
fn expect(path: &Path, field: &str, ok: bool, reason: String) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(SimError::corrupt(path, field, reason))
    }
}

/// The manifest's own fields: camera names, state and action names, box slots, image side and
/// the statistics' widths.
fn check_manifest(m: &Manifest, mpath: &Path) -> Result<()> {
    expect(
        mpath,
        "camera_names",
        m.camera_names == CAMERA_NAMES,
        format!("{:?}, expected {CAMERA_NAMES:?}", m.camera_names),
    )?;
    expect(
        mpath,
        "state_names",
        !m.state_names.is_empty(),
        "empty, expected a name per state dimension".into(),
    )?;
    expect(
        mpath,
        "action_names",
        !m.action_names.is_empty(),
        "empty, expected a name per action dimension".into(),
    )?;
    expect(
        mpath,
        "max_boxes",
        m.max_boxes == MAX_BOXES,
        format!("{}, expected {MAX_BOXES}", m.max_boxes),
    )?;
    expect(
        mpath,
        "image_side",
        m.image_side == m.sim.image_side && actgaze_core::PatchGrid::new(m.image_side).is_ok(),
        format!("{} (sim.image_side = {})", m.image_side, m.sim.image_side),
    )?;
    expect(
        mpath,
        "norm_stats",
        m.norm_stats.state.dims() == m.state_names.len()
            && m.norm_stats.action.dims() == m.action_names.len(),
        format!(
            "state {} and action {} dimensions, the names say {} and {}",
            m.norm_stats.state.dims(),
            m.norm_stats.action.dims(),
            m.state_names.len(),
            m.action_names.len()
        ),
    )?;
    Ok(())
}

/// A shard's bytes, checked against the manifest's size and SHA-256, and its path.
fn read_shard(
    dir: &Path,
    mpath: &Path,
    shard: &ShardEntry,
) -> Result<(std::path::PathBuf, Vec<u8>)> {
    if shard.file.contains(['/', '\\']) || shard.file.starts_with('.') {
        return Err(SimError::corrupt(
            mpath,
            "shards.file",
            format!("`{}` is not a plain file name", shard.file),
        ));
    }
    let path = dir.join(&shard.file);
    let bytes = actgaze_core::io::read(&path)?;
    if bytes.len() as u64 != shard.bytes {
        return Err(SimError::corrupt(
            &path,
            "bytes",
            format!(
                "{} bytes on disk, the manifest says {} (truncated or replaced)",
                bytes.len(),
                shard.bytes
            ),
        ));
    }
    let sum = sha256_hex(&bytes);
    if sum != shard.sha256 {
        return Err(SimError::corrupt(
            &path,
            "sha256",
            format!("{sum}, the manifest says {}", shard.sha256),
        ));
    }
    Ok((path, bytes))
}

fn tensor<'a>(
    st: &'a SafeTensors<'a>,
    path: &Path,
    name: &str,
    dtype: Dtype,
    shape: &[usize],
) -> Result<&'a [u8]> {
    let t = st
        .tensor(name)
        .map_err(|e| SimError::corrupt(path, name, format!("missing: {e}")))?;
    if t.dtype() != dtype || t.shape() != shape {
        return Err(SimError::corrupt(
            path,
            name,
            format!(
                "{:?} {:?}, expected {dtype:?} {shape:?}",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    Ok(t.data())
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Episode `entry` of the shard `st`, following `instruction` (its own, or the manifest's).
fn read_episode(
    st: &SafeTensors<'_>,
    path: &Path,
    (entry, instruction): (&EpisodeEntry, &String),
    side: usize,
    (state_dim, action_dim): (usize, usize),
) -> Result<EpisodeRecord> {
    let name = format!("ep{:06}", entry.index);
    let t = entry.steps;
    let images = tensor(
        st,
        path,
        &format!("{name}.images"),
        Dtype::U8,
        &[t, VIEWS, 3, side, side],
    )?
    .to_vec();
    let rows = |field: &str, dims: usize| -> Result<Rows> {
        let key = format!("{name}.{field}");
        let v = floats(tensor(st, path, &key, Dtype::F32, &[t, dims])?);
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(SimError::corrupt(
                path,
                key,
                format!("non-finite value at {i}"),
            ));
        }
        Rows::from_flat(dims, v).map_err(|e| SimError::corrupt(path, key, e.to_string()))
    };
    let states = rows("state", state_dim)?;
    let actions = rows("action", action_dim)?;
    let key = format!("{name}.phase");
    let phases = tensor(st, path, &key, Dtype::U8, &[t])?
        .iter()
        .map(|&p| {
            Phase::from_index(p).ok_or_else(|| {
                SimError::corrupt(path, key.as_str(), format!("phase code {p} is not in 0..6"))
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let key = format!("{name}.gt_count");
    let counts = tensor(st, path, &key, Dtype::U8, &[t, VIEWS])?;
    if let Some(c) = counts.iter().find(|&&c| c as usize > MAX_BOXES) {
        return Err(SimError::corrupt(
            path,
            key,
            format!("{c} boxes, at most {MAX_BOXES}"),
        ));
    }
    let boxes = floats(tensor(
        st,
        path,
        &format!("{name}.gt_boxes"),
        Dtype::F32,
        &[t, VIEWS, MAX_BOXES, 4],
    )?);
    let gt_boxes = (0..t)
        .map(|s| {
            std::array::from_fn(|v| {
                (0..counts[s * VIEWS + v] as usize)
                    .map(|k| {
                        let o = ((s * VIEWS + v) * MAX_BOXES + k) * 4;
                        PixelBox {
                            x0: boxes[o],
                            y0: boxes[o + 1],
                            x1: boxes[o + 2],
                            y1: boxes[o + 3],
                        }
                    })
                    .collect()
            })
        })
        .collect();
    let object_boxes = read_object_boxes(st, path, &name, t, side)?;
    Ok(EpisodeRecord {
        seed: entry.seed,
        instruction: instruction.clone(),
        success: entry.success,
        images,
        states,
        actions,
        phases,
        gt_boxes,
        object_boxes,
    })
}

/// The `.object_visible` and `.object_boxes` tensors of episode `name`: flags 0 or 1, and every
/// visible box finite with `0 <= x0 < x1 <= side` and `0 <= y0 < y1 <= side`.
fn read_object_boxes(
    st: &SafeTensors<'_>,
    path: &Path,
    name: &str,
    t: usize,
    side: usize,
) -> Result<Vec<ObjectBoxes>> {
    let vkey = format!("{name}.object_visible");
    let visible = tensor(st, path, &vkey, Dtype::U8, &[t, VIEWS, OBJECTS])?;
    if let Some(i) = visible.iter().position(|&f| f > 1) {
        return Err(SimError::corrupt(
            path,
            vkey,
            format!("flag {} at {i}, expected 0 or 1", visible[i]),
        ));
    }
    let bkey = format!("{name}.object_boxes");
    let boxes = floats(tensor(
        st,
        path,
        &bkey,
        Dtype::F32,
        &[t, VIEWS, OBJECTS, 4],
    )?);
    let s = side as f32;
    let mut slots = Vec::with_capacity(visible.len());
    for (i, (&flag, c)) in visible.iter().zip(boxes.chunks_exact(4)).enumerate() {
        if flag == 0 {
            slots.push(None);
            continue;
        }
        let b = PixelBox {
            x0: c[0],
            y0: c[1],
            x1: c[2],
            y1: c[3],
        };
        let inside = |lo: f32, hi: f32| 0.0 <= lo && lo < hi && hi <= s;
        if !(inside(b.x0, b.x1) && inside(b.y0, b.y1)) {
            return Err(SimError::corrupt(
                path,
                bkey,
                format!(
                    "visible box {i} is {b:?}, expected 0 <= x0 < x1 <= {side} and \
                     0 <= y0 < y1 <= {side}"
                ),
            ));
        }
        slots.push(Some(b));
    }
    Ok(slots
        .chunks_exact(VIEWS * OBJECTS)
        .map(|f| std::array::from_fn(|v| std::array::from_fn(|k| f[v * OBJECTS + k])))
        .collect())
}
