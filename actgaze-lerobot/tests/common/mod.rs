//! Helpers shared by the dataset tests: a scratch directory per test, the small simulator
//! config they record with, writing a dataset, editing its `info.json`, and reading back a
//! copy that a test has broken.
// Each test binary uses its own part of these helpers.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use actgaze_core::config::SimConfig;
use actgaze_core::{NormKind, TaskName};
use actgaze_lerobot::{LeRobotError, ReadConfig, WriteConfig, read_dataset, write_dataset};
use actgaze_sim::Dataset;

/// An empty scratch directory for the test `name`, unique to this process.
pub fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-lerobot-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A 64-px simulator (the AV1 encoder takes 64 px and more) with episodes of at most
/// `max_steps` steps.
pub fn sim(max_steps: usize) -> SimConfig {
    SimConfig {
        image_side: 64,
        supersample: 1,
        max_steps,
        ..SimConfig::default()
    }
}

/// [`sim`] with episodes of at most 40 steps, what most dataset tests record.
pub fn short_sim() -> SimConfig {
    sim(40)
}

/// [`read_cfg`] at [`short_sim`].
pub fn short_read_cfg() -> ReadConfig {
    read_cfg(&short_sim())
}

/// `episodes` straw demonstrations from `seed` at `sim`, z-scored.
pub fn straw(episodes: usize, seed: u64, sim: &SimConfig) -> Dataset {
    Dataset::generate(TaskName::Straw, episodes, seed, sim, NormKind::ZScore).expect("generates")
}

/// How our reader reads a dataset written from the straw task at `sim`'s side.
pub fn read_cfg(sim: &SimConfig) -> ReadConfig {
    ReadConfig::actgaze(sim, TaskName::Straw, NormKind::ZScore)
}

/// `data` written with the default settings into the scratch directory `name`.
pub fn write_to(data: &Dataset, name: &str) -> PathBuf {
    write_with(data, name, &WriteConfig::default())
}

/// `data` written with `cfg` into the scratch directory `name`.
pub fn write_with(data: &Dataset, name: &str, cfg: &WriteConfig) -> PathBuf {
    let dir = tmp(name);
    write_dataset(data, &dir, cfg).expect("writes");
    dir
}

/// Rewrites `dir`'s `meta/info.json` through `f`.
pub fn edit_info(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("reads")).expect("json");
    f(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).expect("json")).expect("writes");
}

/// The error our reader gives for `data`, written into `name` and then broken by `breaker`.
pub fn refused(
    data: &Dataset,
    name: &str,
    cfg: &ReadConfig,
    breaker: impl FnOnce(&Path),
) -> LeRobotError {
    let dir = write_to(data, name);
    breaker(&dir);
    let read = read_dataset(&dir, cfg);
    std::fs::remove_dir_all(&dir).ok();
    match read {
        Ok(_) => panic!("{name}: the broken dataset was read"),
        Err(e) => e,
    }
}

/// Rewrites the parquet file `path`, replacing the columns `f` returns a new array for.
pub fn rewrite(
    path: &Path,
    f: impl Fn(&str, &arrow_array::ArrayRef) -> Option<arrow_array::ArrayRef>,
) {
    let t = actgaze_lerobot::table::Table::read(path).expect("reads");
    assert_eq!(t.batches.len(), 1, "our writer writes one batch per file");
    let columns = t
        .names()
        .into_iter()
        .zip(t.batches[0].columns().to_vec())
        .map(|(name, col)| {
            let new = f(&name, &col).unwrap_or(col);
            (name, new)
        })
        .collect();
    actgaze_lerobot::table::write_parquet(path, columns, Default::default()).expect("writes");
}
