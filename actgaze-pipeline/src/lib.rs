//! The jobs of the command line, above training and evaluation: what `cargo xtask train`,
//! `eval`, `demos`, `dataset` and one experiment of `reproduce` do once their arguments are
//! parsed and the backend is chosen.
//!
//! - [`main_job`]: the main job (the training recipe's parts, then the report, the loss curves),
//!   the report of a finished run, and the report of a run on a foreign dataset;
//! - [`experiment`]: one experiment of `actgaze_eval::reproduction`'s plan, trained through the
//!   recipe and evaluated, with its done marker;
//! - [`demos`]: the expert demonstrations in actgaze's format or as a LeRobot dataset, and a
//!   LeRobot dataset read as training would read it.
//!
//! Every job owns its output directory while it runs ([`own_dir`], an
//! [`actgaze_core::lock::DirLock`]): a second job on the same directory refuses.
//!
//! Training (`actgaze-train`) and evaluation (`actgaze-eval`) never import each other; this
//! crate is where they meet. The process scheduler of `reproduce` and argument parsing stay in
//! xtask.

pub mod demos;
pub mod error;
pub mod experiment;
pub mod main_job;

use std::path::Path;
use std::process::Command;

use actgaze_core::lock::{DirLock, clear_temporaries};

use actgaze_train::RunInfo;
use burn::tensor::Device;

pub use error::{PipelineError, Result};

/// The backend a job computes on, with what it prints and records in the run's metadata.
#[derive(Debug, Clone)]
pub struct Compute {
    /// The inference device; `.autodiff()` gives the training device.
    pub device: Device,
    /// `flex` or `wgpu`.
    pub name: &'static str,
    /// Device description.
    pub description: String,
    /// Worker threads of the host pool (the CPU backend's compute threads).
    pub threads: usize,
}

impl Compute {
    /// The line every command prints before it works.
    pub fn banner(&self) -> String {
        format!(
            "backend: {} | device: {} | threads: {}",
            self.name, self.description, self.threads
        )
    }

    /// What a run records about where it was trained, with the checkout's commit.
    pub fn run_info(&self) -> RunInfo {
        RunInfo {
            git_commit: git_commit(),
            backend: self.name.into(),
            device: self.description.clone(),
            threads: self.threads,
        }
    }
}

/// Takes `dir` for this job ([`DirLock`]) and clears the temporary files a killed job's atomic
/// writes left there; reports a stale lock taken over and the files cleared.
///
/// # Errors
/// [`actgaze_core::CoreError::Locked`] when another running job holds `dir`; I/O errors.
pub fn own_dir(dir: &Path) -> Result<DirLock> {
    let lock = DirLock::acquire(dir)?;
    if let Some(pid) = lock.stale() {
        tracing::warn!(
            "warning: {} was locked by process {pid}, which no longer runs (its job was \
             interrupted); taken over",
            dir.display()
        );
    }
    let cleared = clear_temporaries(dir)?;
    if !cleared.is_empty() {
        tracing::warn!(
            "cleared {} temporary file{} of an interrupted job in {}",
            cleared.len(),
            if cleared.len() == 1 { "" } else { "s" },
            dir.display()
        );
    }
    Ok(lock)
}

/// The commit of the working tree, or `unknown` outside a git checkout.
pub fn git_commit() -> String {
    Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}
