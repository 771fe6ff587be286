//! States and actions of any width: a dataset with a 7-wide state and an 8-wide action (a
//! 7-DoF arm's joints, and its joint targets plus a gripper) reads back at those widths and
//! values, with the widths taken from `info.json`; a shape that is not one-dimensional, an
//! empty one and a parquet row of the wrong width are refused naming the file and field.
//!
//! Needs the `video` feature (the system's FFmpeg): `cargo test -p actgaze-lerobot --features video`.
#![cfg(feature = "video")]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use actgaze_core::NormKind;
use actgaze_lerobot::table::Table;
use actgaze_lerobot::{LeRobotError, WriteConfig, read_dataset, write_dataset};
use actgaze_sim::dataset::fit_norm_stats;
use actgaze_sim::{Dataset, Rows};
use arrow_array::{ArrayRef, ListArray, types::Float32Type};

const STATE_WIDTH: usize = 7;
const ACTION_WIDTH: usize = 8;

mod common;

use common::{edit_info, tmp};

use common::{short_read_cfg as read_cfg, short_sim as sim};

/// The simulator's episodes (their frames) with 7-wide states and 8-wide actions: every value
/// distinct per dimension, frame and episode, so a swapped or dropped column shows.
fn wide_dataset() -> Dataset {
    let mut data = common::straw(2, 5, &sim());
    for (e, ep) in data.episodes.iter_mut().enumerate() {
        let widen = |width: usize, rows: &Rows| {
            let values = (0..rows.len())
                .flat_map(|t| {
                    (0..width).map(move |d| {
                        rows[t][d % rows.width()] + (d * 100 + t) as f32 * 0.01 + e as f32
                    })
                })
                .collect();
            Rows::from_flat(width, values).expect("whole rows")
        };
        ep.states = widen(STATE_WIDTH, &ep.states);
        ep.actions = widen(ACTION_WIDTH, &ep.actions);
    }
    data.state_names = (0..STATE_WIDTH).map(|i| format!("joint{i}")).collect();
    data.action_names = (0..ACTION_WIDTH).map(|i| format!("target{i}")).collect();
    data.norm_stats = fit_norm_stats(&data.episodes, NormKind::ZScore).expect("statistics");
    data
}

fn written(name: &str) -> (Dataset, PathBuf) {
    let data = wide_dataset();
    let dir = common::write_to(&data, name);
    (data, dir)
}

#[test]
fn a_7_wide_state_and_8_wide_action_read_back_at_their_widths_and_values() {
    let (data, dir) = written("roundtrip");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta/info.json")).expect("info"))
            .expect("json");
    assert_eq!(
        info["features"]["observation.state"]["shape"],
        serde_json::json!([7])
    );
    assert_eq!(info["features"]["action"]["shape"], serde_json::json!([8]));
    assert!(
        info.get("actgaze").is_none(),
        "not the simulator's widths, so not marked as its demonstrations"
    );

    let back = read_dataset(&dir, &read_cfg()).expect("reads");
    std::fs::remove_dir_all(&dir).ok();
    assert!(!back.from_simulator && !back.has_gt_boxes);
    let b = &back.dataset;
    assert_eq!((b.state_dim(), b.action_dim()), (STATE_WIDTH, ACTION_WIDTH));
    assert!(!b.has_sim_widths());
    assert_eq!(b.state_names, data.state_names);
    assert_eq!(b.action_names, data.action_names);
    assert_eq!(b.episodes.len(), data.episodes.len());
    for (ea, eb) in data.episodes.iter().zip(&b.episodes) {
        assert_eq!(eb.states.width(), STATE_WIDTH);
        assert_eq!(eb.actions.width(), ACTION_WIDTH);
        assert_eq!(ea.states, eb.states);
        assert_eq!(ea.actions, eb.actions);
    }
    // The normalization is fitted at the dataset's widths, over the same values.
    assert_eq!(b.norm_stats.state.dims(), STATE_WIDTH);
    assert_eq!(b.norm_stats.action.dims(), ACTION_WIDTH);
    assert_eq!(b.norm_stats, data.norm_stats);
}

fn refused(name: &str, breaker: impl FnOnce(&Path)) -> LeRobotError {
    common::refused(&wide_dataset(), name, &read_cfg(), breaker)
}

#[test]
fn a_shape_that_is_not_one_dimensional_or_is_empty_is_refused_naming_info_json_and_the_field() {
    for (shape, says) in [
        (serde_json::json!([2, 4]), "one dimension"),
        (serde_json::json!([]), "one dimension"),
        (serde_json::json!([0]), "empty"),
    ] {
        let err = refused("shape", |d| {
            edit_info(d, |v| v["features"]["action"]["shape"] = shape.clone())
        });
        assert!(
            matches!(&err, LeRobotError::Field { path, field, reason }
                if path.ends_with("meta/info.json")
                    && field == "features.action.shape"
                    && reason.contains(says)),
            "{shape}: {err}"
        );
    }
}

#[test]
fn a_parquet_row_of_the_wrong_width_is_refused_naming_the_file_column_and_row() {
    let err = refused("row", |d| {
        let path = d.join("data/chunk-000/file-000.parquet");
        let t = Table::read(&path).expect("reads");
        assert_eq!(t.batches.len(), 1, "our writer writes one batch");
        let action = t.f32_rows("action", ACTION_WIDTH).expect("8 wide");
        // Row 3 loses its last value; every other row keeps its 8.
        let rows: Vec<Option<Vec<Option<f32>>>> = action
            .chunks_exact(ACTION_WIDTH)
            .enumerate()
            .map(|(i, r)| {
                let keep = if i == 3 {
                    ACTION_WIDTH - 1
                } else {
                    ACTION_WIDTH
                };
                Some(r[..keep].iter().copied().map(Some).collect())
            })
            .collect();
        let ragged: ArrayRef = Arc::new(ListArray::from_iter_primitive::<Float32Type, _, _>(rows));
        let columns = t
            .names()
            .into_iter()
            .zip(t.batches[0].columns().to_vec())
            .map(|(name, col)| {
                let col = if name == "action" {
                    ragged.clone()
                } else {
                    col
                };
                (name, col)
            })
            .collect();
        actgaze_lerobot::table::write_parquet(&path, columns, Default::default()).expect("writes");
    });
    assert!(
        matches!(&err, LeRobotError::Field { path, field, reason }
            if path.ends_with("data/chunk-000/file-000.parquet")
                && field == "action"
                && reason.contains("row 3 has 7 values")
                && reason.contains("says 8")),
        "{err}"
    );
}

#[test]
fn a_dataset_whose_rows_disagree_with_its_names_is_not_written() {
    let mut data = wide_dataset();
    data.action_names.pop();
    let dir = tmp("names");
    let err = write_dataset(&data, &dir, &WriteConfig::default()).expect_err("7 names, 8 values");
    assert!(
        matches!(&err, LeRobotError::InvalidArgument { .. }) && err.to_string().contains("8"),
        "{err}"
    );
    assert!(!dir.exists());
}
