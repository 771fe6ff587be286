//! `metrics.jsonl`: one [`MetricLine`] per line (`stage`, `step`, and the values of that step).

use std::io::Write;
use std::path::{Path, PathBuf};

pub use actgaze_core::run::MetricLine;

use actgaze_core::io::IoContext;

use crate::error::Result;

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
    /// [`crate::TrainError::Io`].
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .io("open", path)?;
        Ok(MetricsLog {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Drops the records of `stage` after `step` (an interrupted run's lines past its last
    /// checkpoint), so a resumed run logs each step once.
    ///
    /// # Errors
    /// [`crate::TrainError::Io`].
    pub fn truncate_stage_after(path: &Path, stage: &str, step: usize) -> Result<()> {
        let Ok(text) = std::fs::read_to_string(path) else {
            return Ok(());
        };
        // A line that does not parse is an interrupted write past the checkpoint: dropped too.
        let kept: Vec<&str> = text
            .lines()
            .filter(|line| {
                MetricLine::parse(line).is_ok_and(|m| !(m.stage == stage && m.step > step))
            })
            .collect();
        let mut out = kept.join("\n");
        if !out.is_empty() {
            out.push('\n');
        }
        actgaze_core::run::atomic_write(path, out.as_bytes())?;
        Ok(())
    }

    /// Appends one line.
    ///
    /// # Errors
    /// [`crate::TrainError::Io`].
    pub fn log(&mut self, line: &MetricLine) -> Result<()> {
        let text = serde_json::to_string(line).expect("a metric line serializes");
        Ok(writeln!(self.file, "{text}").io("append to", &self.path)?)
    }
}

/// Reads every line of `stage` from a metrics file (lines that do not parse are skipped).
///
/// # Errors
/// [`crate::TrainError::Io`].
pub fn read_stage(path: &Path, stage: &str) -> Result<Vec<MetricLine>> {
    let text = actgaze_core::io::read_to_string(path)?;
    Ok(text
        .lines()
        .filter_map(|l| MetricLine::parse(l).ok())
        .filter(|m| m.stage == stage)
        .collect())
}
