//! The file half of loading a checkpoint, shared by the policy's and the gaze head's: a
//! checkpoint is a safetensors weights file and a JSON beside it that records its schema, the
//! weights' length and SHA-256, and whatever the network needs to be rebuilt. [`read_checkpoint`]
//! reads the JSON, checks its schema and the caller's own checks, reads the weights and checks
//! them against the JSON; every failure names the offending file. Building the network from the
//! bytes is the caller's (this crate has no burn).
//!
//! ```
//! use actgaze_core::checkpoint::{CheckpointFileError, WeightsMeta, read_checkpoint};
//! use actgaze_core::run::{atomic_write, sha256_hex};
//!
//! #[derive(serde::Deserialize)]
//! struct Meta { schema: u32, weights_bytes: u64, weights_sha256: String, width: usize }
//!
//! impl WeightsMeta for Meta {
//!     const SCHEMA: u32 = 1;
//!     fn schema(&self) -> u32 { self.schema }
//!     fn weights_bytes(&self) -> u64 { self.weights_bytes }
//!     fn weights_sha256(&self) -> &str { &self.weights_sha256 }
//! }
//!
//! let dir = std::env::temp_dir().join(format!("actgaze-ckpt-doc-{}", std::process::id()));
//! let (weights, meta) = (dir.join("net.safetensors"), dir.join("net.json"));
//! atomic_write(&weights, b"weights")?;
//! let json = format!(
//!     r#"{{"schema": 1, "weights_bytes": 7, "weights_sha256": "{}", "width": 0}}"#,
//!     sha256_hex(b"weights")
//! );
//! atomic_write(&meta, json.as_bytes())?;
//! let width_positive = |m: &Meta| if m.width > 0 { Ok(()) } else { Err("width 0".to_string()) };
//! let err = read_checkpoint(&weights, &meta, width_positive).err().expect("width 0 is rejected");
//! assert!(matches!(err, CheckpointFileError::Invalid { ref path, .. } if path == &meta));
//! # std::fs::remove_dir_all(&dir).ok();
//! # Ok::<(), actgaze_core::CoreError>(())
//! ```

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

use crate::io::{self, IoError};
use crate::run::verify_weights;

/// The JSON beside a checkpoint's weights, as far as the shared checks need it.
pub trait WeightsMeta: DeserializeOwned {
    /// The schema version this reader reads.
    const SCHEMA: u32;
    /// The schema version in the file.
    fn schema(&self) -> u32;
    /// The recorded length of the weights file in bytes.
    fn weights_bytes(&self) -> u64;
    /// The recorded lowercase hex SHA-256 of the weights file.
    fn weights_sha256(&self) -> &str;
}

/// Why a checkpoint's files cannot be used; each crate turns it into its own error.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointFileError {
    /// A file that cannot be read.
    #[error(transparent)]
    Io(#[from] IoError),
    /// A file that exists but cannot be used: JSON that does not parse, another schema, a failed
    /// caller check (naming the JSON), weights of another length or checksum (naming the
    /// weights).
    #[error("{path}: {reason}")]
    Invalid {
        /// The offending file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

fn invalid(path: &Path, reason: String) -> CheckpointFileError {
    CheckpointFileError::Invalid {
        path: path.to_path_buf(),
        reason,
    }
}

/// Reads and checks a checkpoint's JSON: it parses as `M`, has schema [`WeightsMeta::SCHEMA`],
/// and passes `check` (the caller's own checks, e.g. that its configuration can build a network).
///
/// # Errors
/// [`CheckpointFileError::Io`] when `meta` cannot be read; [`CheckpointFileError::Invalid`]
/// naming `meta` with `cannot parse JSON: ...`, `schema N (expected M)` or `check`'s reason.
pub fn read_meta<M: WeightsMeta>(
    meta: &Path,
    check: impl FnOnce(&M) -> Result<(), String>,
) -> Result<M, CheckpointFileError> {
    let text = io::read_to_string(meta)?;
    let record: M = serde_json::from_str(&text)
        .map_err(|e| invalid(meta, format!("cannot parse JSON: {e}")))?;
    if record.schema() != M::SCHEMA {
        return Err(invalid(
            meta,
            format!("schema {} (expected {})", record.schema(), M::SCHEMA),
        ));
    }
    check(&record).map_err(|reason| invalid(meta, reason))?;
    Ok(record)
}

/// [`read_meta`], then the weights file, checked against the length and SHA-256 the JSON
/// records. Returns the JSON and the weights' bytes.
///
/// # Errors
/// As [`read_meta`]; [`CheckpointFileError::Io`] when `weights` cannot be read,
/// [`CheckpointFileError::Invalid`] naming `weights` when it is truncated or corrupt.
pub fn read_checkpoint<M: WeightsMeta>(
    weights: &Path,
    meta: &Path,
    check: impl FnOnce(&M) -> Result<(), String>,
) -> Result<(M, Vec<u8>), CheckpointFileError> {
    let record = read_meta(meta, check)?;
    let bytes = io::read(weights)?;
    verify_weights(
        &bytes,
        record.weights_bytes(),
        record.weights_sha256(),
        meta,
    )
    .map_err(|reason| invalid(weights, reason))?;
    Ok((record, bytes))
}

/// `bytes` of a safetensors file with its JSON header's keys in sorted order, so that the same
/// weights always give the same file (and the same SHA-256). burn writes the header's
/// `__metadata__` map in hash order, which differs from process to process. The header is
/// padded with spaces to a multiple of 8 bytes, as safetensors recommends; the tensor data and
/// their offsets (relative to the end of the header) are unchanged. Bytes that do not hold a
/// readable header are returned as they are, for the reader to reject with its own error.
pub fn canonical_safetensors(bytes: Vec<u8>) -> Vec<u8> {
    let Some(len) = bytes.get(..8) else {
        return bytes;
    };
    let len = u64::from_le_bytes(len.try_into().expect("8 bytes"));
    let Some(end) = usize::try_from(len).ok().and_then(|n| n.checked_add(8)) else {
        return bytes;
    };
    let Some(header) = bytes.get(8..end) else {
        return bytes;
    };
    // serde_json's maps are B-trees here (no `preserve_order`), so they serialize sorted.
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(header) else {
        return bytes;
    };
    let mut text = serde_json::to_string(&value).expect("a parsed header serializes");
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - end);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&bytes[end..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::{atomic_write, sha256_hex};

    #[derive(Debug, serde::Deserialize)]
    struct Meta {
        schema: u32,
        weights_bytes: u64,
        weights_sha256: String,
    }

    impl WeightsMeta for Meta {
        const SCHEMA: u32 = 2;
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

    /// A checkpoint's two files in a scratch directory that is removed when this is dropped.
    struct Files {
        w: PathBuf,
        m: PathBuf,
    }

    impl Drop for Files {
        fn drop(&mut self) {
            if let Some(dir) = self.w.parent() {
                let _ = std::fs::remove_dir_all(dir);
            }
        }
    }

    fn files(name: &str, json: &str, weights: &[u8]) -> Files {
        let dir = std::env::temp_dir().join(format!("actgaze-ckpt-{name}-{}", std::process::id()));
        let (w, m) = (dir.join("w.safetensors"), dir.join("w.json"));
        atomic_write(&w, weights).expect("writable");
        atomic_write(&m, json.as_bytes()).expect("writable");
        Files { w, m }
    }

    fn json(schema: u32, len: usize, sha: &str) -> String {
        format!(r#"{{"schema": {schema}, "weights_bytes": {len}, "weights_sha256": "{sha}"}}"#)
    }

    fn reason(e: CheckpointFileError, file: &Path) -> String {
        match e {
            CheckpointFileError::Invalid { path, reason } => {
                assert_eq!(path, file);
                reason
            }
            other => panic!("expected Invalid, got {other}"),
        }
    }

    #[test]
    fn a_good_checkpoint_reads_back_its_bytes() {
        let f = files("good", &json(2, 3, &sha256_hex(b"abc")), b"abc");
        let (meta, bytes) = read_checkpoint::<Meta>(&f.w, &f.m, |_| Ok(())).expect("valid");
        assert_eq!(meta.weights_bytes, 3);
        assert_eq!(bytes, b"abc");
    }

    #[test]
    fn each_failure_names_its_file() {
        let sha = sha256_hex(b"abc");
        let f = files("schema", &json(1, 3, &sha), b"abc");
        let e = read_checkpoint::<Meta>(&f.w, &f.m, |_| Ok(())).expect_err("schema 1");
        assert_eq!(reason(e, &f.m), "schema 1 (expected 2)");

        let f = files("check", &json(2, 3, &sha), b"abc");
        let e = read_checkpoint::<Meta>(&f.w, &f.m, |_| Err("too wide".into())).expect_err("check");
        assert_eq!(reason(e, &f.m), "too wide");

        let f = files("json", "{", b"abc");
        let e = read_checkpoint::<Meta>(&f.w, &f.m, |_| Ok(())).expect_err("bad JSON");
        assert!(reason(e, &f.m).starts_with("cannot parse JSON: "));

        let f = files("short", &json(2, 4, &sha), b"abc");
        let e = read_checkpoint::<Meta>(&f.w, &f.m, |_| Ok(())).expect_err("truncated");
        assert!(reason(e, &f.w).contains("truncated"));

        let f = files("sha", &json(2, 3, &sha256_hex(b"abd")), b"abc");
        let e = read_checkpoint::<Meta>(&f.w, &f.m, |_| Ok(())).expect_err("corrupt");
        assert!(reason(e, &f.w).contains("corrupt"));

        let missing = f.w.with_file_name("missing.safetensors");
        let f = files("missing", &json(2, 3, &sha), b"abc");
        match read_checkpoint::<Meta>(&missing, &f.m, |_| Ok(())).expect_err("missing") {
            CheckpointFileError::Io(e) => {
                assert_eq!((e.op, e.path.as_path()), ("read", missing.as_path()))
            }
            other => panic!("expected Io, got {other}"),
        }
    }

    /// A safetensors file of one 2-float tensor whose header's metadata keys are in `order`.
    fn safetensors(order: &[(&str, &str)]) -> Vec<u8> {
        let meta: Vec<String> = order
            .iter()
            .map(|(k, v)| format!(r#""{k}":"{v}""#))
            .collect();
        let header = format!(
            r#"{{"__metadata__":{{{}}},"w":{{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}}}"#,
            meta.join(",")
        );
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(&[0, 0, 128, 63, 0, 0, 0, 64]);
        out
    }

    #[test]
    fn canonical_safetensors_sorts_the_header_and_keeps_the_data() {
        let a = safetensors(&[
            ("version", "0.22.1"),
            ("format", "pt"),
            ("producer", "burn"),
        ]);
        let b = safetensors(&[
            ("producer", "burn"),
            ("version", "0.22.1"),
            ("format", "pt"),
        ]);
        assert_ne!(a, b);
        let (ca, cb) = (canonical_safetensors(a.clone()), canonical_safetensors(b));
        assert_eq!(
            ca, cb,
            "the same header in another order gives the same bytes"
        );
        let n = u64::from_le_bytes(ca[..8].try_into().expect("8 bytes")) as usize;
        assert_eq!(n % 8, 0, "padded to 8 bytes");
        let header: serde_json::Value = serde_json::from_slice(&ca[8..8 + n]).expect("json");
        assert_eq!(
            header,
            serde_json::from_slice::<serde_json::Value>(&a[8..a.len() - 8]).expect("json")
        );
        assert_eq!(&ca[8 + n..], &a[a.len() - 8..], "the tensor data");
        assert_eq!(
            canonical_safetensors(ca.clone()),
            ca,
            "canonical is a fixed point"
        );
        // Unreadable bytes come back as they are.
        for junk in [vec![], vec![1, 2, 3], vec![255; 16], {
            let mut t = a.clone();
            t[9] = b'x';
            t
        }] {
            assert_eq!(canonical_safetensors(junk.clone()), junk);
        }
    }
}
