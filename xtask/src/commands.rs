//! The bodies of `train`, `eval` and `demos`: fill the library calls from validated arguments.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use actgaze_core::{Condition, ExperimentConfig, TaskName};
use actgaze_sim::Dataset;
use actgaze_train::recipe::{self, Part};
use actgaze_train::{RunInfo, TrainContext};
use anyhow::{Context, bail};

use crate::backend::SelectedBackend;

/// A pipeline step of `cargo xtask train --stages`: a training part, or the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Step {
    /// Training: perception pretraining and Stage I, Stage II, or the base and Stage III.
    Train(Part),
    /// Closed-loop evaluation and the report.
    Eval,
}

/// Every step, in order.
pub const ALL: [Step; 4] = [
    Step::Train(Part::One),
    Step::Train(Part::Two),
    Step::Train(Part::Three),
    Step::Eval,
];

/// Parses `all` or a comma-separated list of `1`, `2`, `3`, `eval`.
pub fn parse_stages(text: &str) -> anyhow::Result<Vec<Step>> {
    if text.trim() == "all" {
        return Ok(ALL.to_vec());
    }
    let mut steps = Vec::new();
    for part in text.split(',').map(str::trim) {
        steps.push(match part {
            "1" => Step::Train(Part::One),
            "2" => Step::Train(Part::Two),
            "3" => Step::Train(Part::Three),
            "eval" => Step::Eval,
            other => bail!("--stages: unknown stage `{other}` (use 1, 2, 3, eval or all)"),
        });
    }
    steps.sort();
    steps.dedup();
    Ok(steps)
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

/// Writes the run's loss-curve plots (`loss-<stage>.svg`); a failure is reported, not fatal.
pub fn loss_curves(dir: &Path) {
    match actgaze_eval::plot::write_loss_curves(dir) {
        Ok(files) if !files.is_empty() => println!(
            "loss curves: {}",
            files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        Ok(_) => {}
        Err(e) => eprintln!("warning: no loss-curve plots for {}: {e}", dir.display()),
    }
}

/// `cargo xtask train`: the recipe's training parts, then the report.
pub fn train(
    cfg: ExperimentConfig,
    out: &Path,
    steps: &[Step],
    resume: bool,
    backend: &SelectedBackend,
) -> anyhow::Result<()> {
    let started = Instant::now();
    let info = RunInfo {
        git_commit: git_commit(),
        backend: backend.name.into(),
        device: backend.description.clone(),
        threads: backend.threads,
    };
    println!(
        "run: {} (task {}, preset {})",
        out.display(),
        cfg.task,
        cfg.name
    );
    let mut ctx = TrainContext::prepare(
        cfg.clone(),
        out,
        backend.device.clone(),
        &info,
        resume,
        true,
    )?;
    let parts: Vec<Part> = steps
        .iter()
        .filter_map(|s| match s {
            Step::Train(p) => Some(*p),
            Step::Eval => None,
        })
        .collect();
    recipe::train(&mut ctx, &parts)?;
    if steps.contains(&Step::Eval) && !ctx.source.simulated() {
        dataset_report(&ctx, out, backend)?;
    } else if steps.contains(&Step::Eval) {
        if resume && out.join("report.json").is_file() {
            println!(
                "eval: {} exists, skipped",
                out.join("report.json").display()
            );
        } else {
            let seeds = actgaze_sim::eval_seeds(cfg.eval.seed_start, cfg.eval.episodes)?;
            let stem = actgaze_eval::report::free_stem(out, "report")?;
            let (report, path) = actgaze_eval::report::evaluate_and_report(
                out,
                &stem,
                Condition::Clean,
                &seeds,
                &actgaze_eval::report::Methods::standard(out),
                &backend.device,
                backend.name,
            )?;
            println!("\n{}", actgaze_eval::report::to_markdown(&report));
            println!(
                "wrote {} (and .md, -records.json, -heatmaps/)",
                path.display()
            );
        }
    }
    loss_curves(out);
    println!("done in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// The report of a run on a foreign LeRobot dataset: held-out validation action loss of
/// Stage I, base and ActGaze, and heatmaps of held-out frames (no S_GT, no success).
fn dataset_report(ctx: &TrainContext, out: &Path, backend: &SelectedBackend) -> anyhow::Result<()> {
    let mut val_loss = Vec::new();
    for name in ["stage1", "base", "stage3"] {
        let net = ctx.load_policy(name, &backend.device)?;
        let loss = actgaze_train::policy_stage::validation_loss(ctx, &net)?;
        val_loss.push((name.to_string(), f64::from(loss)));
    }
    let frames = ctx.data.val_subset(4);
    let side = ctx.data.dataset.image_side();
    let heatmap_frames = frames
        .iter()
        .map(|f| {
            let ep = &ctx.data.dataset.episodes[f.episode];
            Ok(actgaze_eval::sgt::SgtFrame {
                seed: ep.seed,
                t: f.t,
                phase: ep.phases[f.t],
                images: ep.frame_image(f.t, side)?,
                state: ep.states[f.t].to_vec(),
                instruction: ctx.data.dataset.instruction.clone(),
                mask: vec![false; actgaze_train::VIEWS * actgaze_core::PATCHES_PER_VIEW],
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let dir = match &ctx.source {
        actgaze_train::DataSource::LeRobot { dir, .. } => dir.clone(),
        actgaze_train::DataSource::Simulator => out.to_path_buf(),
    };
    let input = actgaze_eval::dataset_report::DatasetReportInput {
        dataset: dir,
        episodes: ctx.data.dataset.episodes.len(),
        frames: ctx.data.dataset.frames(),
        val_frames: ctx
            .data
            .val_frames()
            .len()
            .min(actgaze_train::policy_stage::VAL_FRAMES),
        val_loss,
        heatmap_frames,
    };
    let stem = actgaze_eval::report::free_stem(out, "report-dataset")?;
    let (report, path) =
        actgaze_eval::dataset_report::write_dataset_report(out, &stem, &input, &backend.device)?;
    println!("\n{}", actgaze_eval::dataset_report::to_markdown(&report));
    println!("wrote {} (and .md, -heatmaps/)", path.display());
    Ok(())
}

/// Sets `[data.lerobot]`'s camera keys from `VIEW=KEY` arguments.
pub fn apply_cameras(cfg: &mut ExperimentConfig, cameras: &[String]) -> anyhow::Result<()> {
    for arg in cameras {
        let (view, key) = arg
            .split_once('=')
            .with_context(|| format!("--camera `{arg}`: expected VIEW=KEY"))?;
        let slot = match view.trim() {
            "head" => &mut cfg.data.lerobot.head,
            "wrist_left" => &mut cfg.data.lerobot.wrist_left,
            "wrist_right" => &mut cfg.data.lerobot.wrist_right,
            other => {
                bail!("--camera `{arg}`: unknown view `{other}` (head, wrist_left, wrist_right)")
            }
        };
        *slot = key.trim().to_string();
    }
    Ok(())
}

/// `cargo xtask demos --format lerobot`: the expert demonstrations as a LeRobot v3.0 dataset.
pub fn demos_lerobot(
    cfg: &ExperimentConfig,
    task: TaskName,
    episodes: usize,
    seed: u64,
    out: &Path,
    crf: u32,
) -> anyhow::Result<()> {
    if out.exists() {
        bail!("{} exists; choose another --out", out.display());
    }
    let started = Instant::now();
    let data = Dataset::generate(task, episodes, seed, &cfg.sim, cfg.data.norm)?;
    let generated = started.elapsed().as_secs_f64();
    let write_cfg = actgaze_lerobot::WriteConfig {
        video: actgaze_lerobot::VideoConfig {
            crf,
            ..Default::default()
        },
    };
    let written = actgaze_lerobot::write_dataset(&data, out, &write_cfg)?;
    println!(
        "wrote LeRobot {} dataset {} ({} episodes, {} frames, 3 AV1 videos, {:.1} MB) in {:.1} s \
         ({:.1} s generating)",
        actgaze_lerobot::CODEBASE_VERSION,
        out.display(),
        written.episodes,
        written.frames,
        written.bytes as f64 / 1e6,
        started.elapsed().as_secs_f64(),
        generated
    );
    Ok(())
}

/// `cargo xtask dataset`: reads a LeRobot dataset as training would, prints what it holds and
/// the read speed, and with `shards` the speed of reading actgaze's own format beside it.
pub fn dataset(cfg: &ExperimentConfig, dir: &Path, shards: Option<&Path>) -> anyhow::Result<()> {
    let started = Instant::now();
    let read = actgaze_train::data::read_lerobot(cfg, dir)?;
    let secs = started.elapsed().as_secs_f64();
    let d = &read.dataset;
    let frames = d.frames();
    println!(
        "{}: LeRobot {}, {} episodes, {} frames, {} fps, robot {}, instruction \"{}\"",
        dir.display(),
        actgaze_lerobot::CODEBASE_VERSION,
        d.episodes.len(),
        frames,
        read.fps,
        read.robot_type.as_deref().unwrap_or("-"),
        d.instruction
    );
    println!(
        "views: {} (source sizes {:?}), resized to {} px; ground-truth boxes: {}; from the \
         simulator: {}",
        cfg.data.lerobot.cameras().join(", "),
        read.source_sizes,
        d.image_side(),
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

/// `cargo xtask eval`: the full report (S_GT, paired success, heatmaps, records) of a finished
/// run under a new stem beside the old reports, and with `untrained` also the success of a
/// freshly initialized policy on the same seeds (`eval-<condition>.json`).
pub fn eval(
    run: &Path,
    condition: Condition,
    episodes: Option<usize>,
    seeds: Option<std::ops::Range<u64>>,
    untrained: bool,
    backend: &SelectedBackend,
) -> anyhow::Result<()> {
    let cfg = ExperimentConfig::load(&actgaze_core::run::RunLayout::new(run).config())
        .with_context(|| format!("{} is not a run directory", run.display()))?;
    actgaze_vision::set_kernels(cfg.kernels);
    let seeds: Vec<u64> = match (seeds, episodes) {
        (Some(range), _) => {
            let v: Vec<u64> = range.collect();
            actgaze_sim::eval_seeds(v[0], v.len())?
        }
        (None, n) => actgaze_sim::eval_seeds(cfg.eval.seed_start, n.unwrap_or(cfg.eval.episodes))?,
    };
    let stem = actgaze_eval::report::free_stem(run, "report")?;
    let (report, path) = actgaze_eval::report::evaluate_and_report(
        run,
        &stem,
        condition,
        &seeds,
        &actgaze_eval::report::Methods::standard(run),
        &backend.device,
        backend.name,
    )?;
    println!("{}", actgaze_eval::report::to_markdown(&report));
    println!(
        "wrote {} (and .md, -records.json, -heatmaps/)",
        path.display()
    );
    if untrained {
        let report =
            actgaze_eval::success::evaluate_run(run, condition, &seeds, &backend.device, true)?;
        let path = actgaze_eval::success::write_new(run, &format!("eval-{condition}"), &report)?;
        println!("{}", actgaze_eval::success::to_markdown(&report));
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// `cargo xtask demos`.
pub fn demos(
    cfg: &ExperimentConfig,
    task: TaskName,
    episodes: usize,
    seed: u64,
    out: &Path,
) -> anyhow::Result<()> {
    if out.join("manifest.json").exists() {
        bail!(
            "{} already holds a dataset; choose another --out",
            out.display()
        );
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_parse() {
        assert_eq!(parse_stages("all").expect("valid").len(), 4);
        assert_eq!(
            parse_stages("3,1").expect("valid"),
            vec![Step::Train(Part::One), Step::Train(Part::Three)]
        );
        assert!(parse_stages("4").is_err());
    }
}
