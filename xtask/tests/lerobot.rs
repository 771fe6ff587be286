//! LeRobot datasets on the command line: `cargo xtask demos --format lerobot` writes one (split
//! into several files with `--episodes-per-file`),
//! `cargo xtask train --dataset` trains the smoke preset on it as a foreign dataset (no
//! simulator, no ground truth) and reports the held-out validation action loss and heatmaps,
//! a dataset with a 7-wide state and an 8-wide action trains a policy of those widths, and bad
//! input fails with the file and field named.
//!
//! Needs xtask's `lerobot` feature (the system's FFmpeg): `cargo test -p xtask --features lerobot --test lerobot`.
#![cfg(feature = "lerobot")]

use std::path::Path;
use std::process::Output;

use actgaze_core::run::{RunLayout, read_json};
use actgaze_core::{ExperimentConfig, NormKind, TaskName};
use actgaze_eval::dataset_report::DatasetReport;
use actgaze_sim::dataset::fit_norm_stats;
use actgaze_sim::{Dataset, Rows};

mod common;
use common::root;

fn xtask(args: &[&str], paths: &[(&str, &Path)]) -> (Output, String) {
    let mut cmd = common::xtask();
    cmd.args(args);
    for (flag, path) in paths {
        cmd.arg(flag).arg(path);
    }
    common::output(&mut cmd)
}

#[test]
fn a_foreign_lerobot_dataset_trains_and_reports_validation_loss_and_heatmaps() {
    let dir = common::scratch("lerobot");
    let config = common::write_config(&dir, &common::smoke());
    let data = dir.join("demos");
    let (out, text) = xtask(
        &[
            "demos",
            "--format",
            "lerobot",
            "--task",
            "straw",
            "--episodes",
            "4",
        ],
        &[("--config", &config), ("--out", &data)],
    );
    assert!(out.status.success(), "demos failed:\n{text}");
    assert!(data.join("meta/info.json").is_file());

    // Without its `actgaze` block the dataset reads as anyone's: no boxes, no simulator.
    let info = data.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).expect("info")).expect("json");
    v.as_object_mut().expect("object").remove("actgaze");
    std::fs::write(&info, v.to_string()).expect("info");

    let run = dir.join("run");
    let (out, text) = xtask(
        &["train", "--backend", "cpu"],
        &[("--config", &config), ("--dataset", &data), ("--out", &run)],
    );
    assert!(out.status.success(), "train failed:\n{text}");
    assert!(text.contains("ground-truth boxes: no"), "{text}");
    let report: DatasetReport = read_json(&run.join("report-dataset.json")).expect("report");
    for name in ["stage1", "base", "stage3"] {
        let loss = report.val_loss.get(name).copied().unwrap_or(f64::NAN);
        assert!(loss.is_finite() && loss > 0.0, "{name}: {loss}");
    }
    assert!(report.s_gt.starts_with("unavailable"));
    assert!(!report.heatmaps.is_empty());
    // The sheets are labelled as the benchmark's are: a row per map, a column per camera named
    // by the view and the dataset's feature, the frame underneath, the colour bar.
    for h in &report.heatmaps {
        assert!(h.ends_with(".svg"), "{h}");
        let svg = std::fs::read_to_string(run.join(h)).expect("a labelled sheet");
        let labels = text_elements(&svg);
        for label in [
            "base attention",
            "gaze head",
            "ActGaze attention",
            "head",
            "observation.images.head",
            "wrist_right",
            "observation.images.wrist_right",
            "map value / the view&apos;s peak over all rows",
        ] {
            assert!(
                labels.iter().any(|t| t == label),
                "{h} lacks {label}: {labels:?}"
            );
        }
        assert!(
            svg.contains("data:image/png;base64,"),
            "{h} lacks its frame"
        );
        assert!(
            run.join(h.replace(".svg", ".png")).is_file(),
            "{h}: the overlay beside it"
        );
    }
    let md = std::fs::read_to_string(run.join("report-dataset.md")).expect("report.md");
    assert!(md.contains(&format!("]({})", report.heatmaps[0])), "{md}");
    assert!(
        !run.join("report.json").exists(),
        "no simulator report on foreign data"
    );
    let saved = ExperimentConfig::load(&run.join("config.toml")).expect("config");
    assert_eq!(saved.data.source.as_deref(), Some(data.as_path()));

    // A camera key the dataset does not have: refused, naming info.json and the key.
    let (out, text) = xtask(
        &[
            "train",
            "--backend",
            "cpu",
            "--camera",
            "head=observation.images.cam_high",
        ],
        &[
            ("--config", &config),
            ("--dataset", &data),
            ("--out", &dir.join("run2")),
        ],
    );
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains("info.json") && text.contains("observation.images.cam_high"),
        "{text}"
    );
    assert!(
        !dir.join("run2").exists(),
        "a dataset that fails to read leaves no run behind"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn demos_episodes_per_file_splits_the_export_and_it_reads_back_whole() {
    let dir = common::scratch("split");
    let config = root().join("configs/smoke.toml");
    let data = dir.join("demos");
    let demos = |extra: &[&str], out: &Path| {
        let mut args = vec!["demos", "--task", "straw", "--episodes", "3"];
        args.extend_from_slice(extra);
        xtask(&args, &[("--config", &config), ("--out", out)])
    };
    let (out, text) = demos(&["--format", "lerobot", "--episodes-per-file", "2"], &data);
    assert!(out.status.success(), "demos failed:\n{text}");
    assert!(
        text.contains("2 data files, 2 AV1 videos per camera"),
        "{text}"
    );
    // Episodes 0-1 in file-000, episode 2 in file-001, of every kind.
    for f in [
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-001.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-001.parquet",
        "videos/observation.images.head/chunk-000/file-000.mp4",
        "videos/observation.images.wrist_right/chunk-000/file-001.mp4",
    ] {
        assert!(data.join(f).is_file(), "{f}:\n{text}");
    }
    assert!(!data.join("data/chunk-000/file-002.parquet").exists());
    let (out, text) = xtask(&["dataset"], &[("--config", &config), ("--dataset", &data)]);
    assert!(out.status.success(), "dataset failed:\n{text}");
    assert!(text.contains("3 episodes"), "{text}");

    // 0 episodes a file, and a split of the safetensors format, are refused naming the flag.
    for extra in [
        &["--format", "lerobot", "--episodes-per-file", "0"][..],
        &["--episodes-per-file", "2"][..],
    ] {
        let (out, text) = demos(extra, &dir.join("refused"));
        assert!(!out.status.success(), "{extra:?}: {text}");
        assert!(text.contains("--episodes-per-file"), "{extra:?}: {text}");
        assert!(!dir.join("refused").exists(), "{extra:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `data` with its states widened to 7 and its actions to 8 values per frame (the simulator's
/// values cycled, each dimension shifted), named like a 7-DoF arm's joints and joint targets
/// plus a gripper, with `norm` statistics fitted at those widths.
fn widened(mut data: Dataset, norm: NormKind) -> Dataset {
    for ep in &mut data.episodes {
        let widen = |width: usize, rows: &Rows| {
            let values = rows
                .iter()
                .flat_map(|r| (0..width).map(move |d| r[d % r.len()] + 0.1 * d as f32))
                .collect();
            Rows::from_flat(width, values).expect("whole rows")
        };
        ep.states = widen(7, &ep.states);
        ep.actions = widen(8, &ep.actions);
    }
    data.state_names = (1..=7).map(|i| format!("joint{i}")).collect();
    data.action_names = (1..=7)
        .map(|i| format!("joint{i}_target"))
        .chain(["gripper".to_string()])
        .collect();
    data.norm_stats = fit_norm_stats(&data.episodes, norm).expect("statistics");
    data
}

#[test]
fn a_dataset_with_a_7_wide_state_and_an_8_wide_action_trains_a_policy_of_those_widths() {
    let dir = common::scratch("widths");
    let cfg = common::smoke();
    assert!(
        cfg.policy.action_space.is_target(),
        "the preset asks for targets, which do not apply to these widths"
    );
    let config = common::write_config(&dir, &cfg);
    let sim = Dataset::generate(TaskName::Straw, 4, cfg.seed, &cfg.sim, cfg.data.norm)
        .expect("demonstrations");
    let data = dir.join("arm7");
    actgaze_lerobot::write_dataset(
        &widened(sim, cfg.data.norm),
        &data,
        &actgaze_lerobot::WriteConfig::default(),
    )
    .expect("writes");

    let run = dir.join("run");
    let (out, text) = xtask(
        &["train", "--backend", "cpu"],
        &[("--config", &config), ("--dataset", &data), ("--out", &run)],
    );
    assert!(out.status.success(), "train failed:\n{text}");
    assert!(text.contains("state 7 and action 8 wide"), "{text}");
    assert!(text.contains("used as recorded"), "{text}");
    let layout = RunLayout::new(&run);
    for name in ["stage1", "base", "stage3"] {
        let meta: serde_json::Value = read_json(&layout.checkpoint_meta(name)).expect("metadata");
        assert_eq!(meta["config"]["state_dim"], 7, "{name}");
        assert_eq!(meta["config"]["action_dim"], 8, "{name}");
        // Executing it returns the actions as recorded, not targets minus the state.
        assert_eq!(meta["config"]["policy"]["action_space"], "delta", "{name}");
        let widths = |v: &serde_json::Value| v.as_array().map_or(0, Vec::len);
        assert_eq!(widths(&meta["norm"]["state"]["offset"]), 7, "{name}");
        assert_eq!(widths(&meta["norm"]["action"]["offset"]), 8, "{name}");
    }
    let report: DatasetReport = read_json(&run.join("report-dataset.json")).expect("report");
    for name in ["stage1", "base", "stage3"] {
        let loss = report.val_loss.get(name).copied().unwrap_or(f64::NAN);
        assert!(loss.is_finite() && loss > 0.0, "{name}: {loss}");
    }
    assert!(!report.heatmaps.is_empty());
    assert!(
        !run.join("report.json").exists(),
        "no simulator on foreign data"
    );

    // The quick preset pretrains on the simulator's object poses, which this dataset lacks:
    // refused before a run directory exists.
    let quick_run = dir.join("quick-run");
    let (out, text) = xtask(
        &["train", "--backend", "cpu"],
        &[
            ("--config", &root().join("configs/quick.toml")),
            ("--dataset", &data),
            ("--out", &quick_run),
        ],
    );
    assert!(
        !out.status.success(),
        "pretraining on foreign data:\n{text}"
    );
    assert!(text.contains("pretrain.optim.steps"), "{text}");
    assert!(!quick_run.exists(), "a refused run leaves no directory");

    // `dataset` reads it as training does and says its widths.
    let (out, text) = xtask(&["dataset"], &[("--config", &config), ("--dataset", &data)]);
    assert!(out.status.success(), "dataset failed:\n{text}");
    assert!(
        text.contains("state 7 wide (joint1, ") && text.contains("action 8 wide (joint1_target, "),
        "{text}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The trimmed contents of an SVG document's `<text>` elements.
fn text_elements(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|rest| {
            let body = &rest[rest.find('>')? + 1..];
            Some(body[..body.find("</text>")?].trim().to_owned())
        })
        .collect()
}
