//! Checkpoints: the network's weights as safetensors (readable from Python with the standard
//! `safetensors` package) and a JSON beside them with everything needed to rebuild and use the
//! network: its config, the tokenizer, the normalization statistics, the weights' length and
//! SHA-256, and free-form extra fields for the trainer (step, optimizer position, ...).
//!
//! Both files are written atomically (temporary file, then rename), weights first. Loading
//! validates the JSON, the config, the weights' length and checksum (the file half shared with
//! the gaze head's checkpoints, [`actgaze_core::checkpoint::read_checkpoint`]), and that every
//! parameter was found with the right shape; any failure names the offending file.

use std::collections::BTreeMap;
use std::path::Path;

use actgaze_core::NormStats;
use actgaze_core::checkpoint::{self, WeightsMeta};
use actgaze_core::run::{atomic_write, sha256_hex};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::config::PolicyNetConfig;
use crate::error::{PolicyError, Result};
use crate::model::PolicyNet;
use crate::tokenizer::Tokenizer;

/// The JSON written beside a checkpoint's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Schema version ([`CheckpointMeta::SCHEMA`]).
    pub schema: u32,
    /// The network's configuration.
    pub config: PolicyNetConfig,
    /// The instruction tokenizer.
    pub tokenizer: Tokenizer,
    /// State and action normalization statistics.
    pub norm: NormStats,
    /// Length of the weights file in bytes.
    pub weights_bytes: u64,
    /// Lowercase hex SHA-256 of the weights file.
    pub weights_sha256: String,
    /// Free-form fields for the trainer (step, optimizer position, ...).
    #[serde(default)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl CheckpointMeta {
    /// The current schema version.
    pub const SCHEMA: u32 = 1;
}

impl WeightsMeta for CheckpointMeta {
    const SCHEMA: u32 = CheckpointMeta::SCHEMA;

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

/// What a checkpoint stores besides the weights.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointContents {
    /// The network's configuration.
    pub config: PolicyNetConfig,
    /// The instruction tokenizer.
    pub tokenizer: Tokenizer,
    /// Normalization statistics.
    pub norm: NormStats,
    /// Free-form trainer fields.
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn checkpoint_error(path: &Path, reason: impl Into<String>) -> PolicyError {
    PolicyError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Checks that a tokenizer and statistics fit a network configuration.
pub(crate) fn check_contents(
    config: &PolicyNetConfig,
    tokenizer: &Tokenizer,
    norm: &NormStats,
) -> Result<()> {
    config.validate()?;
    if tokenizer.vocab_size() != config.vocab_size {
        return Err(PolicyError::config(
            "vocab_size",
            format!(
                "{} differs from the tokenizer's vocabulary size {}",
                config.vocab_size,
                tokenizer.vocab_size()
            ),
        ));
    }
    if tokenizer.max_len() != config.policy.max_language_tokens {
        return Err(PolicyError::config(
            "policy.max_language_tokens",
            format!(
                "{} differs from the tokenizer's length {}",
                config.policy.max_language_tokens,
                tokenizer.max_len()
            ),
        ));
    }
    for (what, norm_dims, dims) in [
        ("state_dim", norm.state.dims(), config.state_dim),
        ("action_dim", norm.action.dims(), config.action_dim),
    ] {
        if norm_dims != dims
            || norm.state.scale.len() != norm.state.offset.len()
            || norm.action.scale.len() != norm.action.offset.len()
        {
            return Err(PolicyError::config(
                what,
                format!("{dims} differs from the normalizer's {norm_dims} dimensions"),
            ));
        }
    }
    Ok(())
}

/// Saves `net` to `weights` (safetensors) and `contents` to `meta` (JSON), both atomically.
///
/// # Errors
/// [`PolicyError::Config`] when the contents do not fit each other, [`PolicyError::Core`] for
/// I/O errors (naming the file), [`PolicyError::Checkpoint`] when serialization fails.
pub fn save_checkpoint(
    net: &PolicyNet,
    contents: &CheckpointContents,
    weights: &Path,
    meta: &Path,
) -> Result<()> {
    check_contents(&contents.config, &contents.tokenizer, &contents.norm)?;
    let mut store = SafetensorsStore::from_bytes(None);
    net.save_into(&mut store)
        .map_err(|e| checkpoint_error(weights, format!("cannot serialize weights: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| checkpoint_error(weights, format!("cannot serialize weights: {e}")))?;
    let bytes = actgaze_core::checkpoint::canonical_safetensors(bytes);
    atomic_write(weights, &bytes)?;
    let record = CheckpointMeta {
        schema: CheckpointMeta::SCHEMA,
        config: contents.config.clone(),
        tokenizer: contents.tokenizer.clone(),
        norm: contents.norm.clone(),
        weights_bytes: bytes.len() as u64,
        weights_sha256: sha256_hex(&bytes),
        extra: contents.extra.clone(),
    };
    let text =
        serde_json::to_string_pretty(&record).expect("checkpoint metadata serializes to JSON");
    atomic_write(meta, text.as_bytes())?;
    Ok(())
}

/// Reads and validates a checkpoint's JSON.
///
/// # Errors
/// [`PolicyError::Io`] when it cannot be read, [`PolicyError::Checkpoint`] (naming `meta`) when
/// it does not parse, has another schema, or holds an impossible configuration.
pub fn read_meta(meta: &Path) -> Result<CheckpointMeta> {
    Ok(checkpoint::read_meta(meta, check_meta)?)
}

/// The policy's own check of its JSON: the config, tokenizer and statistics fit each other.
fn check_meta(record: &CheckpointMeta) -> std::result::Result<(), String> {
    check_contents(&record.config, &record.tokenizer, &record.norm).map_err(|e| e.to_string())
}

/// Loads a checkpoint onto `device` (use `device.autodiff()` to continue training).
///
/// # Errors
/// [`PolicyError::Io`] when a file cannot be read; [`PolicyError::Checkpoint`] naming the file
/// when the JSON is invalid or the weights are truncated, corrupt, or do not match the config.
pub fn load_checkpoint(
    weights: &Path,
    meta: &Path,
    device: &Device,
) -> Result<(PolicyNet, CheckpointMeta)> {
    let (record, bytes) = checkpoint::read_checkpoint(weights, meta, check_meta)?;
    let mut net = record.config.init(device)?;
    // Partial: a mismatch comes back as lists of paths, reported below with a hint.
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true);
    let applied = net
        .load_from(&mut store)
        .map_err(|e| checkpoint_error(weights, format!("cannot read safetensors: {e}")))?;
    if !applied.missing.is_empty() || !applied.unused.is_empty() || !applied.errors.is_empty() {
        let missing: Vec<&str> = applied.missing.iter().map(|(p, _)| p.as_str()).collect();
        // A config saved before `vision.stem` and `policy.state_to_actions` existed reads as the
        // conv stem and the state embedding, which its weights do not have.
        let hint = if missing
            .iter()
            .any(|p| p.starts_with("prefix.vit.stem.") || p.starts_with("expert.state_embed."))
        {
            "; weights saved before `vision.stem` and `policy.state_to_actions` existed need \
             \"stem\": \"linear\" and \"state_to_actions\": false in the JSON's config"
        } else {
            ""
        };
        return Err(checkpoint_error(
            weights,
            format!(
                "does not match the config: missing {missing:?}, unused {:?}, errors {:?}{hint}",
                applied.unused, applied.errors
            ),
        ));
    }
    Ok((net, record))
}
