//! What the run-level integration tests share: one test at a time, a scratch directory, the
//! smoke preset, a run's context and its Stage I.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use actgaze_core::ExperimentConfig;
use actgaze_train::policy_stage::{PolicyInit, PolicyMethod};
use actgaze_train::stage_loop::{self, StageSummary};
use actgaze_train::{RunInfo, TrainContext, TrainError};
use burn::tensor::Device;

/// burn's device seed is process-global on the CPU backend: tests that seed and initialize models
/// run one at a time so that each sees its own seeded stream.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Holds the test binary's models for the caller's lifetime.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A fresh scratch directory for the test `name`.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// The smoke preset with its demonstrations under `data`.
pub fn smoke(data: &Path) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("smoke preset");
    cfg.data.dir = data.to_path_buf();
    cfg
}

/// The run information of a test run.
pub fn info() -> RunInfo {
    RunInfo {
        git_commit: "test".into(),
        backend: "flex".into(),
        device: "cpu".into(),
        threads: 1,
    }
}

/// The context of the run `out` under `cfg` on the CPU.
pub fn context(cfg: &ExperimentConfig, out: &Path, resume: bool) -> TrainContext {
    TrainContext::prepare(cfg.clone(), out, Device::flex(), &info(), resume, false)
        .expect("prepare")
}

/// Stage I of the run from scratch (or from its resume slot).
pub fn stage1(ctx: &mut TrainContext) -> Result<StageSummary, TrainError> {
    let mut method = PolicyMethod::stage1(ctx, PolicyInit::Scratch);
    stage_loop::run(ctx, &mut method)
}
