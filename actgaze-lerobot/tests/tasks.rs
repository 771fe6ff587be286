//! Datasets of several tasks: one instruction per episode, from its rows' `task_index` and
//! `meta/tasks.parquet`. A dataset our writer wrote with several instructions reads back
//! exactly (each episode's, and the dataset's); an episode whose rows use two tasks, or a task
//! that `meta/tasks.parquet` does not list, is refused naming the file, the field and the
//! episode.
//!
//! Needs the `video` feature (the system's FFmpeg): `cargo test -p actgaze-lerobot --features video`.
#![cfg(feature = "video")]

use std::sync::Arc;

use actgaze_lerobot::table::Table;
use actgaze_lerobot::{LeRobotError, read_dataset};
use actgaze_sim::Dataset;
use arrow_array::{ArrayRef, Int64Array};

mod common;

use common::rewrite;

const PICK: &str = "pick up the cup";
const PLACE: &str = "place the cup on the saucer";

use common::{short_read_cfg as read_cfg, short_sim as sim};

/// Four straw episodes following three instructions: the task's, then two others, the first of
/// them twice.
fn multi_task() -> Dataset {
    let mut data = common::straw(4, 11, &sim());
    data.episodes[1].instruction = PICK.into();
    data.episodes[2].instruction = PLACE.into();
    data.episodes[3].instruction = PICK.into();
    data
}

#[test]
fn a_dataset_of_several_tasks_reads_back_with_each_episodes_instruction() {
    let data = multi_task();
    let straw = data.instruction.clone();
    let dir = common::write_to(&data, "multi-task");
    // The tasks as LeRobot indexes them: the dataset's instruction first.
    let tasks = Table::read(&dir.join("meta/tasks.parquet")).expect("tasks");
    assert_eq!(tasks.i64s("task_index").expect("index"), [0, 1, 2]);
    assert_eq!(
        tasks.strings("__index_level_0__").expect("strings"),
        [straw.as_str(), PICK, PLACE]
    );
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta/info.json")).expect("info"))
            .expect("json");
    assert_eq!(info["total_tasks"], 3);
    // Each row carries its episode's task.
    let rows = Table::read(&dir.join("data/chunk-000/file-000.parquet")).expect("rows");
    let want: Vec<i64> = data
        .episodes
        .iter()
        .zip([0, 1, 2, 1])
        .flat_map(|(e, k)| std::iter::repeat_n(k, e.len()))
        .collect();
    assert_eq!(rows.i64s("task_index").expect("task_index"), want);

    let back = read_dataset(&dir, &read_cfg()).expect("reads");
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(
        back.tasks.values().collect::<Vec<_>>(),
        [&straw, PICK, PLACE]
    );
    let b = &back.dataset;
    assert_eq!(b.instruction, straw);
    assert_eq!(b.instructions(), [straw.as_str(), PICK, PLACE]);
    let got: Vec<&str> = b.episodes.iter().map(|e| e.instruction.as_str()).collect();
    assert_eq!(got, [straw.as_str(), PICK, PLACE, PICK]);
    for (ea, eb) in data.episodes.iter().zip(&b.episodes) {
        assert_eq!(ea.instruction, eb.instruction);
        assert_eq!(ea.states, eb.states);
        assert_eq!(ea.actions, eb.actions);
        assert_eq!(ea.phases, eb.phases);
        assert_eq!(ea.seed, eb.seed);
    }

    // And on into actgaze's own format and back, every episode's instruction kept.
    let shards = common::tmp("multi-task-shards");
    b.write(&shards).expect("writes shards");
    let again = Dataset::read(&shards).expect("reads shards");
    std::fs::remove_dir_all(&shards).ok();
    assert_eq!(again.instruction, b.instruction);
    assert!(
        again.episodes == b.episodes,
        "the shards hold the episodes as read"
    );
}

#[test]
fn the_dataset_instruction_is_the_lowest_task_index_even_when_no_episode_uses_it() {
    // Every episode follows another instruction than the dataset's.
    let mut data = multi_task();
    data.episodes[0].instruction = PLACE.into();
    let dir = common::write_to(&data, "unused-task");
    let back = read_dataset(&dir, &read_cfg()).expect("reads");
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(back.dataset.instruction, data.instruction);
    assert_eq!(back.tasks.len(), 3);
    let got: Vec<&str> = back
        .dataset
        .episodes
        .iter()
        .map(|e| e.instruction.as_str())
        .collect();
    assert_eq!(got, [PLACE, PICK, PLACE, PICK]);
}

/// The `task_index` column of the data file with the rows of episode `episode` from `row` on
/// set to `task`.
fn retask(dir: &std::path::Path, episode: i64, row: usize, task: i64) {
    rewrite(&dir.join("data/chunk-000/file-000.parquet"), |name, col| {
        (name == "task_index").then(|| {
            let t = Table::read(&dir.join("data/chunk-000/file-000.parquet")).expect("reads");
            let episodes = t.i64s("episode_index").expect("episodes");
            let frames = t.i64s("frame_index").expect("frames");
            let mut tasks = t.i64s("task_index").expect("tasks");
            assert_eq!(tasks.len(), col.len());
            for i in 0..tasks.len() {
                if episodes[i] == episode && frames[i] as usize >= row {
                    tasks[i] = task;
                }
            }
            Arc::new(Int64Array::from(tasks)) as ArrayRef
        })
    });
}

#[test]
fn an_episode_of_two_tasks_is_refused_naming_the_file_the_field_and_the_episode() {
    let err = common::refused(&multi_task(), "two-tasks", &read_cfg(), |d| {
        // Episode 2 (PLACE, task 2) switches to task 1 halfway.
        retask(d, 2, 5, 1)
    });
    assert!(
        matches!(&err, LeRobotError::Field { path, field, reason }
            if path.ends_with("data/chunk-000/file-000.parquet")
                && field == "task_index"
                && reason.contains("episode 2 uses 2 tasks")),
        "{err}"
    );
}

#[test]
fn a_task_index_that_tasks_parquet_does_not_list_is_refused_naming_the_episode() {
    let err = common::refused(&multi_task(), "no-such-task", &read_cfg(), |d| {
        retask(d, 3, 0, 7)
    });
    assert!(
        matches!(&err, LeRobotError::Field { path, field, reason }
            if path.ends_with("data/chunk-000/file-000.parquet")
                && field == "task_index"
                && reason.contains("episode 3: task_index 7 is not in meta/tasks.parquet")),
        "{err}"
    );
}
