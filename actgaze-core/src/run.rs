//! The run-directory layout, its metadata schema and the metric line of `metrics.jsonl`, shared
//! by the trainer (which writes runs) and the evaluator (which reads them) so that neither
//! depends on the other; and atomic file writes, so that an interrupted write never replaces a
//! good file with half a file.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{CoreError, Result};
use crate::io::IoContext;

/// Paths inside a run directory `runs/NAME/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunLayout {
    root: PathBuf,
}

impl RunLayout {
    /// The layout rooted at `root` (nothing is created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        RunLayout { root: root.into() }
    }

    /// The run directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The resolved config, `config.toml`.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// Run metadata, `metadata.json` ([`RunMetadata`]).
    pub fn metadata(&self) -> PathBuf {
        self.root.join("metadata.json")
    }

    /// One JSON object per line of metrics, `metrics.jsonl`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// A checkpoint's weights, e.g. `stage1.safetensors`.
    pub fn checkpoint(&self, name: &str) -> PathBuf {
        self.root.join(format!("{name}.safetensors"))
    }

    /// The JSON beside a checkpoint (its config, normalization statistics, optimizer position).
    pub fn checkpoint_meta(&self, name: &str) -> PathBuf {
        self.root.join(format!("{name}.json"))
    }

    /// A report file, e.g. `report.md`, `report.json`.
    pub fn report(&self, file: &str) -> PathBuf {
        self.root.join(file)
    }

    /// Directory of PNG heatmap overlays.
    pub fn heatmaps(&self) -> PathBuf {
        self.root.join("heatmaps")
    }

    /// Copies checkpoint `from` of run `src` (weights and JSON, each written atomically) to `to`
    /// in this run, unless this run already has `to`'s JSON.
    ///
    /// # Errors
    /// [`CoreError::Io`] naming the file that cannot be read or written.
    pub fn copy_checkpoint_from(&self, src: &RunLayout, from: &str, to: &str) -> Result<()> {
        if self.checkpoint_meta(to).is_file() {
            return Ok(());
        }
        for (a, b) in [
            (src.checkpoint(from), self.checkpoint(to)),
            (src.checkpoint_meta(from), self.checkpoint_meta(to)),
        ] {
            atomic_write(&b, &crate::io::read(&a)?)?;
        }
        Ok(())
    }
}

/// `metadata.json`: what produced a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunMetadata {
    /// Version of the metadata schema.
    pub schema: u32,
    /// Version of actgaze that wrote the run.
    pub actgaze_version: String,
    /// `git rev-parse HEAD` of the working tree, or `unknown`.
    pub git_commit: String,
    /// Backend name (`flex`, `wgpu`).
    pub backend: String,
    /// Device description.
    pub device: String,
    /// Worker threads of the CPU backend (or of the host for GPU backends).
    pub threads: usize,
    /// The master seed.
    pub seed: u64,
    /// Unix time the run was created, seconds.
    pub created_unix: u64,
}

impl RunMetadata {
    /// The current schema version.
    pub const SCHEMA: u32 = 1;
}

/// An 8-bit RGB image (`rgb` row-major, `[height, width, 3]`) as PNG bytes.
///
/// # Errors
/// The encoder's message, when the buffer does not hold `width * height * 3` bytes.
pub fn encode_png(rgb: &[u8], width: usize, height: usize) -> std::result::Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut bytes, width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| e.to_string())?;
    w.write_image_data(rgb).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())?;
    Ok(bytes)
}

/// Writes an 8-bit RGB image as a PNG file, atomically: the one PNG writer of the workspace
/// (heatmap sheets, rendered views).
///
/// # Errors
/// [`CoreError::Png`] or [`CoreError::Io`] naming the file.
pub fn write_png(path: &Path, rgb: &[u8], width: usize, height: usize) -> Result<()> {
    let bytes = encode_png(rgb, width, height).map_err(|message| CoreError::Png {
        path: path.to_path_buf(),
        message,
    })?;
    atomic_write(path, &bytes)
}

/// One line of `metrics.jsonl`: what a stage measured at one optimization step. Training writes
/// these lines and the loss curves and `--resume` read them back, through this one type. A field
/// the stage does not measure is absent from its line; a non-finite value is written as `null`
/// and read back as absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MetricLine {
    /// The stage (`actgaze_core::Stage::name`).
    pub stage: String,
    /// Optimization steps completed.
    pub step: usize,
    /// The stage's training loss (action, gaze or pose loss).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// Learning rate of the step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// Global gradient norm before clipping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<f64>,
    /// Validation loss, on validation steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_loss: Option<f64>,
    /// Stage III and the joint ablation: `||alpha - g_hat||^2`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align_loss: Option<f64>,
    /// Stage III and the joint ablation with PCGrad: cosine of the two terms' gradients.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_cosine: Option<f64>,
    /// Stage II: the within-view candidate term of `L_gaze`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidate_term: Option<f64>,
    /// Stage II: the camera-mass term of `L_gaze`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_term: Option<f64>,
    /// Stage II: the smallest value the candidate term can take on the step's targets
    /// (`mean_t sum_v w_{t,v} H(q_{t,v})`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidate_floor: Option<f64>,
    /// Stage II: the smallest value the camera-mass term can take on the step's targets
    /// (`mean_t H(w_t)`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_floor: Option<f64>,
    /// Stage II: the frozen policy's action loss on the clean batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clean_action_loss: Option<f64>,
    /// Stage II without counterfactual supervision: the map's normalized entropy (1 = uniform).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaze_entropy: Option<f64>,
    /// The joint ablation: the head's `L_gaze`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaze_loss: Option<f64>,
    /// The joint ablation: the head's gradient norm before clipping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaze_grad_norm: Option<f64>,
    /// Pretraining: the validation cross-entropy per in-view keypoint (ln 256 = 5.55 uniform).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_keypoint_loss: Option<f64>,
    /// Stage II: S_GT of the gaze head on its validation frames (held-out demonstrations with
    /// something relevant in view), the curve of the head against Stage II's steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_sgt: Option<f64>,
    /// The grounding baselines: `L_act` of the step (the loss is the weighted sum).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub act_loss: Option<f64>,
    /// The grounding baselines: CoT grounding's `L_box` or implicit grounding's `L_recon`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grounding_loss: Option<f64>,
}

impl MetricLine {
    /// The finite values of the line by field name, sorted by name (without `stage` and
    /// `step`). The names are the serialized fields' own, so a new metric is one field.
    pub fn values(&self) -> Vec<(String, f64)> {
        let serde_json::Value::Object(fields) =
            serde_json::to_value(self).expect("a metric line serializes")
        else {
            unreachable!("a struct serializes to an object")
        };
        fields
            .into_iter()
            .filter(|(k, _)| k != "stage" && k != "step")
            .filter_map(|(k, v)| Some((k, v.as_f64().filter(|x| x.is_finite())?)))
            .collect()
    }

    /// Parses one line of `metrics.jsonl`.
    ///
    /// # Errors
    /// The JSON error (not an object, no string `stage`, no non-negative integer `step`, a
    /// field of the wrong type).
    pub fn parse(line: &str) -> std::result::Result<MetricLine, serde_json::Error> {
        serde_json::from_str(line)
    }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory (`.NAME.PID.tmp`),
/// flushed and synced, then renamed over `path`. Readers see either the old file or the new one,
/// and a write that fails (a full disk) removes its temporary file and leaves the old file as it
/// was. What a killed process leaves is cleared by [`crate::lock::clear_temporaries`].
///
/// # Errors
/// [`CoreError::Io`] naming the file.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    atomic_write_with(path, bytes, |f, bytes| {
        #[cfg(feature = "fault-injection")]
        if let Some(room) = faults::room_for(bytes.len()) {
            f.write_all(&bytes[..room])?;
            return Err(std::io::Error::from_raw_os_error(faults::ENOSPC));
        }
        f.write_all(bytes)
    })
}

/// A full disk on demand, for the fault tests (cargo feature `fault-injection`, off in every
/// build but theirs): after [`faults::disk_full_after`]`(n)`, the [`atomic_write`]s of this
/// process write `n` bytes in all and then fail as a full disk does (`ENOSPC`, part of the file
/// written), until [`faults::disk_freed`].
#[cfg(feature = "fault-injection")]
pub mod faults {
    use std::sync::atomic::{AtomicU64, Ordering};

    /// Linux's "No space left on device".
    pub(crate) const ENOSPC: i32 = 28;

    static ROOM: AtomicU64 = AtomicU64::new(u64::MAX);

    /// From now on, atomic writes fail once `bytes` more bytes were written.
    pub fn disk_full_after(bytes: u64) {
        ROOM.store(bytes, Ordering::SeqCst);
    }

    /// Atomic writes succeed again.
    pub fn disk_freed() {
        ROOM.store(u64::MAX, Ordering::SeqCst);
    }

    /// `None` when `len` bytes fit (and takes them), else the bytes that still fit (and leaves
    /// none).
    pub(crate) fn room_for(len: usize) -> Option<usize> {
        let len = len as u64;
        let left = ROOM.load(Ordering::SeqCst);
        if left == u64::MAX {
            return None;
        }
        if len <= left {
            ROOM.store(left - len, Ordering::SeqCst);
            None
        } else {
            ROOM.store(0, Ordering::SeqCst);
            Some(usize::try_from(left).unwrap_or(usize::MAX))
        }
    }
}

/// [`atomic_write`] with the bytes written into the temporary file by `write` (the fault tests'
/// way to fail part way).
fn atomic_write_with(
    path: &Path,
    bytes: &[u8],
    write: impl FnOnce(&mut std::fs::File, &[u8]) -> std::io::Result<()>,
) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    crate::io::create_dir_all(dir)?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{file_name}.{}.tmp", std::process::id()));
    let mut f = std::fs::File::create(&tmp).io("create", &tmp)?;
    let written = write(&mut f, bytes)
        .io("write", &tmp)
        .and_then(|()| f.sync_all().io("sync", &tmp));
    drop(f);
    let done = written.and_then(|()| std::fs::rename(&tmp, path).io("rename into", path));
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    Ok(done?)
}

/// Lowercase hex SHA-256 of `bytes` (the checksum every manifest and checkpoint JSON records).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Checks a weights file's bytes against the length and SHA-256 its JSON (`meta`) records.
/// Returns the reason on a mismatch, for the caller's error that names the weights file.
///
/// # Errors
/// `"N bytes, but META records M bytes (truncated or replaced file)"` or
/// `"SHA-256 X differs from Y recorded in META (corrupt file)"`.
pub fn verify_weights(
    bytes: &[u8],
    expected_len: u64,
    expected_sha256: &str,
    meta: &Path,
) -> std::result::Result<(), String> {
    if bytes.len() as u64 != expected_len {
        return Err(format!(
            "{} bytes, but {} records {expected_len} bytes (truncated or replaced file)",
            bytes.len(),
            meta.display()
        ));
    }
    let digest = sha256_hex(bytes);
    if digest != expected_sha256 {
        return Err(format!(
            "SHA-256 {digest} differs from {expected_sha256} recorded in {} (corrupt file)",
            meta.display()
        ));
    }
    Ok(())
}

/// Reads and parses a JSON file, naming it in every error.
///
/// # Errors
/// [`CoreError::Io`] or [`CoreError::Json`].
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = crate::io::read_to_string(path)?;
    serde_json::from_str(&text).map_err(|e| CoreError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Serializes `value` as pretty JSON and writes it atomically.
///
/// # Errors
/// [`CoreError::Io`].
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("serializable values serialize");
    atomic_write(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("actgaze-run-{}", std::process::id()));
        let path = dir.join("nested").join("a.json");
        atomic_write(&path, b"one").expect("write");
        atomic_write(&path, b"two").expect("overwrite");
        assert_eq!(std::fs::read(&path).expect("read"), b"two");
        let names: Vec<_> = std::fs::read_dir(path.parent().expect("parent"))
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_write_that_fails_part_way_leaves_the_old_file_and_no_temporary() {
        let dir = std::env::temp_dir().join(format!("actgaze-run-full-{}", std::process::id()));
        let path = dir.join("stage1.safetensors");
        let good = vec![7u8; 4096];
        atomic_write(&path, &good).expect("the good checkpoint");
        // A disk that fills after 1000 bytes of the new checkpoint.
        let err = atomic_write_with(&path, &[9u8; 4096], |f, bytes| {
            f.write_all(&bytes[..1000])?;
            Err(std::io::Error::from(std::io::ErrorKind::StorageFull))
        })
        .expect_err("the disk is full");
        let text = err.to_string();
        assert!(
            text.starts_with("write ") && text.contains(".tmp"),
            "{text}"
        );
        assert_eq!(std::fs::read(&path).expect("read"), good, "the old file");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("stage1.safetensors")]);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn weights_are_verified_by_length_and_checksum() {
        let meta = Path::new("w.json");
        let sha = sha256_hex(b"abc");
        assert_eq!(
            sha,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert!(verify_weights(b"abc", 3, &sha, meta).is_ok());
        assert!(
            verify_weights(b"ab", 3, &sha, meta)
                .expect_err("short")
                .contains("truncated")
        );
        assert!(
            verify_weights(b"abd", 3, &sha, meta)
                .expect_err("flipped")
                .contains("corrupt")
        );
    }

    #[test]
    fn metadata_round_trips_and_bad_json_names_the_file() {
        let dir = std::env::temp_dir().join(format!("actgaze-meta-{}", std::process::id()));
        let layout = RunLayout::new(&dir);
        let meta = RunMetadata {
            schema: RunMetadata::SCHEMA,
            actgaze_version: "0.1.0".into(),
            git_commit: "abc".into(),
            backend: "flex".into(),
            device: "cpu".into(),
            threads: 2,
            seed: 7,
            created_unix: 0,
        };
        write_json(&layout.metadata(), &meta).expect("write");
        assert_eq!(
            read_json::<RunMetadata>(&layout.metadata()).expect("read"),
            meta
        );
        std::fs::write(layout.metadata(), "{ truncated").expect("write");
        let err = read_json::<RunMetadata>(&layout.metadata()).expect_err("corrupt");
        assert!(err.to_string().contains("metadata.json"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
