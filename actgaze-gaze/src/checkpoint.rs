//! Checkpoints of the gaze head: the weights as safetensors (burn's store) and a JSON beside them
//! with the head's configuration, the weights' length and SHA-256, and free-form trainer fields.
//! Both files are written atomically (temporary file, then rename; weights first). Loading
//! validates the JSON, the weights' length and checksum (the file half shared with the policy's
//! checkpoints, [`actgaze_core::checkpoint::read_checkpoint`]), and that every parameter was
//! found with the right shape; every failure names the offending file.

use std::collections::BTreeMap;
use std::path::Path;

use actgaze_core::checkpoint::{self, WeightsMeta};
use actgaze_core::run::{atomic_write, sha256_hex};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::error::{GazeError, Result};
use crate::head::{GazeHead, GazeHeadConfig};

/// The JSON written beside a gaze head's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GazeCheckpointMeta {
    /// Schema version ([`GazeCheckpointMeta::SCHEMA`]).
    pub schema: u32,
    /// The head's configuration.
    pub config: GazeHeadConfig,
    /// Length of the weights file in bytes.
    pub weights_bytes: u64,
    /// Lowercase hex SHA-256 of the weights file.
    pub weights_sha256: String,
    /// Free-form fields for the trainer (step, loss, ...).
    #[serde(default)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl GazeCheckpointMeta {
    /// The current schema version.
    pub const SCHEMA: u32 = 1;
}

impl WeightsMeta for GazeCheckpointMeta {
    const SCHEMA: u32 = GazeCheckpointMeta::SCHEMA;

    fn schema(&self) -> u32 {
        self.schema
    }

    fn weights_bytes(&self) -> u64 {
        self.weights_bytes
    }

    fn weights_sha256(&self) -> &str {
        &self.weights_sha256
    }
}

fn checkpoint_error(path: &Path, reason: impl Into<String>) -> GazeError {
    GazeError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Saves `head` to `weights` (safetensors) and its configuration and `extra` to `meta` (JSON),
/// both atomically. In a run directory the paths are
/// `RunLayout::checkpoint("gaze")` and `RunLayout::checkpoint_meta("gaze")`.
///
/// # Errors
/// [`GazeError::Core`] for I/O errors (naming the file), [`GazeError::Checkpoint`] when
/// serialization fails.
pub fn save_gaze_head(
    head: &GazeHead,
    weights: &Path,
    meta: &Path,
    extra: BTreeMap<String, serde_json::Value>,
) -> Result<()> {
    let mut store = SafetensorsStore::from_bytes(None);
    head.save_into(&mut store)
        .map_err(|e| checkpoint_error(weights, format!("cannot serialize weights: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| checkpoint_error(weights, format!("cannot serialize weights: {e}")))?;
    let bytes = actgaze_core::checkpoint::canonical_safetensors(bytes);
    atomic_write(weights, &bytes)?;
    let record = GazeCheckpointMeta {
        schema: GazeCheckpointMeta::SCHEMA,
        config: head.config().clone(),
        weights_bytes: bytes.len() as u64,
        weights_sha256: sha256_hex(&bytes),
        extra,
    };
    let text = serde_json::to_string_pretty(&record)
        .map_err(|e| checkpoint_error(meta, format!("cannot serialize metadata: {e}")))?;
    atomic_write(meta, text.as_bytes())?;
    Ok(())
}

/// Reads and validates a gaze checkpoint's JSON.
///
/// # Errors
/// [`GazeError::Io`] when it cannot be read; [`GazeError::Checkpoint`] naming `meta` when it does
/// not parse, has another schema, or holds an impossible configuration.
pub fn read_gaze_meta(meta: &Path) -> Result<GazeCheckpointMeta> {
    Ok(checkpoint::read_meta(meta, check_meta)?)
}

/// The gaze head's own check of its JSON: the configuration can build a head.
fn check_meta(record: &GazeCheckpointMeta) -> std::result::Result<(), String> {
    record.config.validate().map_err(|e| e.to_string())
}

/// Loads a gaze head onto `device` (use `device.autodiff()` to continue training, or call
/// `.valid()` on a trained head for the frozen Stage III copy).
///
/// # Errors
/// [`GazeError::Io`] when a file cannot be read; [`GazeError::Checkpoint`] naming the file when
/// the JSON is invalid or the weights are truncated, corrupt, or do not fit the configuration.
pub fn load_gaze_head(
    weights: &Path,
    meta: &Path,
    device: &Device,
) -> Result<(GazeHead, GazeCheckpointMeta)> {
    let (record, bytes) = checkpoint::read_checkpoint(weights, meta, check_meta)?;
    let mut head = record.config.init(device)?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes));
    let applied = head
        .load_from(&mut store)
        .map_err(|e| checkpoint_error(weights, format!("cannot read safetensors: {e}")))?;
    if !applied.missing.is_empty() || !applied.unused.is_empty() || !applied.errors.is_empty() {
        let missing: Vec<&str> = applied.missing.iter().map(|(p, _)| p.as_str()).collect();
        return Err(checkpoint_error(
            weights,
            format!(
                "does not match the config: missing {missing:?}, unused {:?}, errors {:?}",
                applied.unused, applied.errors
            ),
        ));
    }
    Ok((head, record))
}
