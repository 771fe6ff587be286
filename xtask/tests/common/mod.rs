//! Helpers the xtask integration tests share: the workspace root, scratch directories, and the
//! smoke preset written with its demonstrations inside a scratch directory.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use actgaze_core::ExperimentConfig;

/// The workspace root (the directory `cargo xtask` runs in).
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lies in the workspace")
        .to_path_buf()
}

/// `cargo xtask` as the tests run it: the test build's binary, in the workspace root.
pub fn xtask() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_xtask"));
    cmd.current_dir(root());
    cmd
}

/// Runs `cmd` to its end: its output, and its stdout and stderr as one text (for assertion
/// messages and for what a command printed).
pub fn output(cmd: &mut Command) -> (Output, String) {
    let output = cmd.output().expect("xtask runs");
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output, text)
}

/// A fresh, empty directory under the system's temporary directory, named for `name` and this
/// process.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-xtask-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch directory");
    dir
}

/// The smoke preset.
pub fn smoke() -> ExperimentConfig {
    ExperimentConfig::load(&root().join("configs/smoke.toml")).expect("smoke preset")
}

/// Writes `cfg` to `dir/smoke.toml` and returns that path.
pub fn write_config(dir: &Path, cfg: &ExperimentConfig) -> PathBuf {
    let config = dir.join("smoke.toml");
    std::fs::write(&config, cfg.to_toml_string()).expect("config");
    config
}

/// The smoke preset with its demonstrations under `dir/data`, written to `dir/smoke.toml`.
pub fn smoke_config(dir: &Path) -> PathBuf {
    let mut cfg = smoke();
    cfg.data.dir = dir.join("data");
    write_config(dir, &cfg)
}
