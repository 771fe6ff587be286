//! `metrics.jsonl`: one JSON object per line (`stage`, `step`, and the values of that step).

use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

use crate::error::{Result, TrainError};

/// Append-only metric log of a run.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens (creating) the log for appending.
    ///
    /// # Errors
    /// [`TrainError::Io`].
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|source| TrainError::Io {
                op: "open",
                path: path.to_path_buf(),
                source,
            })?;
        Ok(MetricsLog {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Drops the records of `stage` after `step` (an interrupted run's lines past its last
    /// checkpoint), so a resumed run logs each step once.
    ///
    /// # Errors
    /// [`TrainError::Io`].
    pub fn truncate_stage_after(path: &Path, stage: &str, step: usize) -> Result<()> {
        let Ok(text) = std::fs::read_to_string(path) else {
            return Ok(());
        };
        let kept: Vec<&str> = text
            .lines()
            .filter(|line| {
                let Ok(Value::Object(m)) = serde_json::from_str::<Value>(line) else {
                    return false;
                };
                let same = m.get("stage").and_then(Value::as_str) == Some(stage);
                let late = m
                    .get("step")
                    .and_then(Value::as_u64)
                    .is_some_and(|s| s as usize > step);
                !(same && late)
            })
            .collect();
        let mut out = kept.join("\n");
        if !out.is_empty() {
            out.push('\n');
        }
        actgaze_core::run::atomic_write(path, out.as_bytes())?;
        Ok(())
    }

    /// Appends one record.
    ///
    /// # Errors
    /// [`TrainError::Io`].
    pub fn log(&mut self, stage: &str, step: usize, values: &[(&str, f64)]) -> Result<()> {
        let mut m = Map::new();
        m.insert("stage".into(), Value::from(stage));
        m.insert("step".into(), Value::from(step));
        for (k, v) in values {
            m.insert(
                (*k).into(),
                serde_json::Number::from_f64(*v).map_or(Value::Null, Value::Number),
            );
        }
        let line = Value::Object(m).to_string();
        writeln!(self.file, "{line}").map_err(|source| TrainError::Io {
            op: "append to",
            path: self.path.clone(),
            source,
        })
    }
}

/// Reads every record of `stage` from a metrics file (for reports and loss curves).
///
/// # Errors
/// [`TrainError::Io`].
pub fn read_stage(path: &Path, stage: &str) -> Result<Vec<Map<String, Value>>> {
    let text = std::fs::read_to_string(path).map_err(|source| TrainError::Io {
        op: "read",
        path: path.to_path_buf(),
        source,
    })?;
    Ok(text
        .lines()
        .filter_map(|l| match serde_json::from_str::<Value>(l) {
            Ok(Value::Object(m)) if m.get("stage").and_then(Value::as_str) == Some(stage) => {
                Some(m)
            }
            _ => None,
        })
        .collect())
}
