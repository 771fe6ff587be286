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
/// manifest and checksummed safetensors shards) in `out`.
///
/// # Errors
/// [`PipelineError::Dir`] when `out` already holds a dataset; simulator and I/O errors.
pub fn demos(
    cfg: &ExperimentConfig,
    task: TaskName,
    episodes: usize,
    seed: u64,
    out: &Path,
) -> Result<()> {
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
    println!(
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
/// says (its video settings and episodes per file).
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
    println!(
        "wrote LeRobot {} dataset {} ({} episodes, {} frames, {} data file{}, {} AV1 video{} \
         per camera, {:.1} MB) in {:.1} s ({:.1} s generating)",
        actgaze_lerobot::CODEBASE_VERSION,
        out.display(),
        written.episodes,
        written.frames,
        files(write_cfg.episodes_per_data_file),
        if files(write_cfg.episodes_per_data_file) == 1 {
            ""
        } else {
            "s"
        },
        files(write_cfg.episodes_per_video_file),
        if files(write_cfg.episodes_per_video_file) == 1 {
            ""
        } else {
            "s"
        },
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
    println!(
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
    println!(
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
    println!(
        "state {} wide ({}), action {} wide ({})",
        d.state_dim(),
        d.state_names.join(", "),
        d.action_dim(),
        d.action_names.join(", ")
    );
    println!("state mean {:?}", d.norm_stats.state);
    println!(
        "read in {secs:.2} s: {:.0} frames/s ({} images/s over 3 views)",
        frames as f64 / secs,
        (3.0 * frames as f64 / secs).round()
    );
    if let Some(shards) = shards {
        let started = Instant::now();
        let own = Dataset::read(shards)?;
        let own_secs = started.elapsed().as_secs_f64();
        println!(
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

#[cfg(test)]
mod tests {
    use super::*;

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
