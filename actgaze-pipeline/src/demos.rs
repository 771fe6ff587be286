//! The expert demonstrations on disk (`cargo xtask demos`), in actgaze's format or as a LeRobot
//! v3.0 dataset, and a LeRobot dataset read as training would read it (`cargo xtask dataset`).

use std::path::Path;
use std::time::Instant;

use actgaze_core::{ExperimentConfig, TaskName};
use actgaze_sim::Dataset;

use crate::error::{PipelineError, Result};

/// Sets `[data.lerobot]`'s camera keys from `VIEW=KEY` arguments (`--camera`).
///
/// # Errors
/// [`PipelineError::Invalid`] for an argument without `=` or an unknown view.
pub fn apply_cameras(cfg: &mut ExperimentConfig, cameras: &[String]) -> Result<()> {
    for arg in cameras {
        let (view, key) = arg.split_once('=').ok_or_else(|| {
            PipelineError::Invalid(format!("--camera `{arg}`: expected VIEW=KEY"))
        })?;
        let slot = match view.trim() {
            "head" => &mut cfg.data.lerobot.head,
            "wrist_left" => &mut cfg.data.lerobot.wrist_left,
            "wrist_right" => &mut cfg.data.lerobot.wrist_right,
            other => {
                return Err(PipelineError::Invalid(format!(
                    "--camera `{arg}`: unknown view `{other}` (head, wrist_left, wrist_right)"
                )));
            }
        };
        *slot = key.trim().to_string();
    }
    Ok(())
}

/// `episodes` expert demonstrations of `task` from seed `seed`, in actgaze's format (a JSON
/// manifest and checksummed safetensors shards) in `out`, which the job holds while it writes
/// ([`crate::own_dir`]).
///
/// # Errors
/// [`PipelineError::Dir`] when `out` already holds a dataset; another job holds `out`;
/// simulator and I/O errors.
pub fn demos(
    cfg: &ExperimentConfig,
    task: TaskName,
    episodes: usize,
    seed: u64,
    out: &Path,
) -> Result<()> {
    let _lock = crate::own_dir(out)?;
    if out.join("manifest.json").exists() {
        return Err(PipelineError::Dir {
            path: out.to_path_buf(),
            reason: "already holds a dataset; choose another --out".into(),
        });
    }
    let started = Instant::now();
    let mut data = Dataset::generate(task, episodes, seed, &cfg.sim, cfg.data.norm)?;
    data.episodes_per_shard = cfg.data.episodes_per_shard;
    let manifest = data.write(out)?;
    tracing::info!(
        "wrote {} ({} episodes, {} frames, {} shards) in {:.1} s",
        out.display(),
        data.episodes.len(),
        data.frames(),
        manifest.shards.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The same demonstrations as [`demos`], written as a LeRobot v3.0 dataset as `write_cfg`
/// says (its video settings and episodes per file). The dataset is written beside `out` and
/// renamed into place, so of two jobs writing the same `out` the second fails at the rename
/// and neither leaves half a dataset.
///
/// # Errors
/// [`PipelineError::Dir`] when `out` exists; simulator, encoding and I/O errors, and a split
/// of `write_cfg` that is 0.
pub fn demos_lerobot(
    cfg: &ExperimentConfig,
    task: TaskName,
    episodes: usize,
    seed: u64,
    out: &Path,
    write_cfg: &actgaze_lerobot::WriteConfig,
) -> Result<()> {
    if out.exists() {
        return Err(PipelineError::Dir {
            path: out.to_path_buf(),
            reason: "exists; choose another --out".into(),
        });
    }
    let started = Instant::now();
    let data = Dataset::generate(task, episodes, seed, &cfg.sim, cfg.data.norm)?;
    let generated = started.elapsed().as_secs_f64();
    let written = actgaze_lerobot::write_dataset(&data, out, write_cfg)?;
    let files = |per_file: usize| written.episodes.div_ceil(per_file);
    let plural = |n: usize| if n == 1 { "" } else { "s" };
    let data_files = files(write_cfg.episodes_per_data_file);
    let cameras = if write_cfg.image_features {
        "cameras as PNG image features".to_string()
    } else {
        let videos = files(write_cfg.episodes_per_video_file);
        format!("{videos} AV1 video{} per camera", plural(videos))
    };
    tracing::info!(
        "wrote LeRobot {} dataset {} ({} episodes, {} frames, {} data file{}, {}, {:.1} MB) in \
         {:.1} s ({:.1} s generating)",
        actgaze_lerobot::CODEBASE_VERSION,
        out.display(),
        written.episodes,
        written.frames,
        data_files,
        plural(data_files),
        cameras,
        written.bytes as f64 / 1e6,
        started.elapsed().as_secs_f64(),
        generated
    );
    Ok(())
}

/// Reads the LeRobot dataset `dir` as training would, prints what it holds and the read speed,
/// and with `shards` the speed of reading actgaze's own format beside it.
///
/// # Errors
/// Dataset errors naming the file and field.
pub fn describe_dataset(cfg: &ExperimentConfig, dir: &Path, shards: Option<&Path>) -> Result<()> {
    let started = Instant::now();
    let read = actgaze_train::data::read_lerobot(cfg, dir)?;
    let secs = started.elapsed().as_secs_f64();
    let d = &read.dataset;
    let frames = d.frames();
    let instructions = d.instructions();
    tracing::info!(
        "{}: LeRobot {}, {} episodes, {} frames, {} fps, robot {}, {} instruction{}: {}",
        dir.display(),
        actgaze_lerobot::CODEBASE_VERSION,
        d.episodes.len(),
        frames,
        read.fps,
        read.robot_type.as_deref().unwrap_or("-"),
        instructions.len(),
        if instructions.len() == 1 { "" } else { "s" },
        instructions
            .iter()
            .map(|i| format!("\"{i}\""))
            .collect::<Vec<_>>()
            .join(", ")
    );
    tracing::info!(
        "views: {} (source sizes {:?}), resized to {} px ({}); ground-truth boxes: {}; from \
         the simulator: {}",
        cfg.data.lerobot.cameras().join(", "),
        read.source_sizes,
        d.image_side(),
        match cfg.data.lerobot.resize {
            actgaze_core::config::ResizeMode::Pad => "padded",
            actgaze_core::config::ResizeMode::Stretch => "stretched",
        },
        if read.has_gt_boxes { "yes" } else { "no" },
        if read.from_simulator { "yes" } else { "no" }
    );
    tracing::info!(
        "state {} wide ({}), action {} wide ({})",
        d.state_dim(),
        d.state_names.join(", "),
        d.action_dim(),
        d.action_names.join(", ")
    );
    let states: Vec<Vec<f32>> = d
        .episodes
        .iter()
        .flat_map(|e| e.states.iter().map(<[f32]>::to_vec))
        .collect();
    let actions: Vec<Vec<f32>> = d
        .episodes
        .iter()
        .flat_map(|e| e.actions.iter().map(<[f32]>::to_vec))
        .collect();
    print!(
        "{}",
        stats_table("state", &d.state_names, &states, &d.norm_stats.state)
    );
    print!(
        "{}",
        stats_table("action", &d.action_names, &actions, &d.norm_stats.action)
    );
    tracing::info!(
        "read in {secs:.2} s: {:.0} frames/s ({} images/s over 3 views)",
        frames as f64 / secs,
        (3.0 * frames as f64 / secs).round()
    );
    if let Some(shards) = shards {
        let started = Instant::now();
        let own = Dataset::read(shards)?;
        let own_secs = started.elapsed().as_secs_f64();
        tracing::info!(
            "safetensors shards {}: {} frames in {own_secs:.2} s: {:.0} frames/s; LeRobot / \
             shards time = {:.1}x",
            shards.display(),
            own.frames(),
            own.frames() as f64 / own_secs,
            secs / own_secs
        );
    }
    Ok(())
}

/// The statistics of one vector feature as a table: per dimension its name, the smallest and
/// largest value over `rows`, and the fitted normalizer's offset and scale.
fn stats_table(
    what: &str,
    names: &[String],
    rows: &[Vec<f32>],
    norm: &actgaze_core::Normalizer,
) -> String {
    let fitted = match norm.kind {
        actgaze_core::NormKind::ZScore => "z-score: offset = mean, scale = std",
        actgaze_core::NormKind::Quantile => {
            "quantile: offset = (q01 + q99) / 2, scale = (q99 - q01) / 2"
        }
    };
    let width = names.iter().map(String::len).max().unwrap_or(0).max(9);
    let mut out = format!(
        "{what} statistics over {} frames ({fitted}):\n  {:<width$} {:>11} {:>11} {:>11} {:>11}\n",
        rows.len(),
        "dimension",
        "min",
        "max",
        "offset",
        "scale"
    );
    for (i, name) in names.iter().enumerate() {
        let values = rows.iter().filter_map(|r| r.get(i).copied());
        let (lo, hi) = values.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
        out.push_str(&format!(
            "  {name:<width$} {lo:>11.4} {hi:>11.4} {:>11.4} {:>11.4}\n",
            norm.offset.get(i).copied().unwrap_or(f32::NAN),
            norm.scale.get(i).copied().unwrap_or(f32::NAN)
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_print_as_a_table_with_one_row_per_dimension() {
        let names = vec!["x".to_string(), "gripper".to_string()];
        let rows = vec![vec![1.0, 0.0], vec![3.0, 1.0]];
        let norm = actgaze_core::Normalizer {
            kind: actgaze_core::NormKind::ZScore,
            offset: vec![2.0, 0.5],
            scale: vec![1.0, 0.5],
        };
        let text = stats_table("state", &names, &rows, &norm);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 4, "{text}");
        assert!(lines[0].starts_with("state statistics over 2 frames (z-score"));
        let cells = |l: &str| l.split_whitespace().map(str::to_string).collect::<Vec<_>>();
        assert_eq!(
            cells(lines[1]),
            ["dimension", "min", "max", "offset", "scale"]
        );
        assert_eq!(
            cells(lines[2]),
            ["x", "1.0000", "3.0000", "2.0000", "1.0000"]
        );
        assert_eq!(
            cells(lines[3]),
            ["gripper", "0.0000", "1.0000", "0.5000", "0.5000"]
        );
        assert!(!text.contains("Normalizer"), "not a Debug struct: {text}");
    }

    #[test]
    fn cameras_set_the_named_view_and_reject_what_is_not_one() {
        let mut cfg = ExperimentConfig::default();
        apply_cameras(&mut cfg, &["head = observation.images.top".into()]).expect("valid");
        assert_eq!(cfg.data.lerobot.head, "observation.images.top");
        for bad in ["head", "elbow=observation.images.x"] {
            let err = apply_cameras(&mut cfg, &[bad.into()]).expect_err(bad);
            assert!(err.to_string().contains(bad), "{err}");
        }
    }
}
