//! The main job (`cargo xtask train`): the training recipe's parts, then the report; and the
//! report of a finished run (`cargo xtask eval`).

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_core::config::Method;
use actgaze_core::io::IoContext;
use actgaze_core::lock::LOCK_FILE;
use actgaze_core::run::RunLayout;
use actgaze_core::{Condition, ExperimentConfig};
use actgaze_eval::report::{Methods, evaluate_and_report, free_stem, to_markdown};
use actgaze_train::metrics::MetricsLog;
use actgaze_train::recipe::{self, Part};
use actgaze_train::{DataSource, TrainContext};

use crate::Compute;
use crate::error::{PipelineError, Result};

/// A step of the main job (`cargo xtask train --stages`): a training part, or the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Step {
    /// Training: perception pretraining and Stage I, Stage II, or the base and Stage III.
    Train(Part),
    /// Closed-loop evaluation and the report.
    Eval,
}

impl Step {
    /// Every step, in order.
    pub const ALL: [Step; 4] = [
        Step::Train(Part::One),
        Step::Train(Part::Two),
        Step::Train(Part::Three),
        Step::Eval,
    ];

    /// Parses `all` or a comma-separated list of `1`, `2`, `3`, `eval`, into steps in order.
    ///
    /// # Errors
    /// [`PipelineError::Invalid`] naming an unknown step.
    pub fn parse_list(text: &str) -> Result<Vec<Step>> {
        if text.trim() == "all" {
            return Ok(Step::ALL.to_vec());
        }
        let mut steps = Vec::new();
        for part in text.split(',').map(str::trim) {
            steps.push(match part {
                "1" => Step::Train(Part::One),
                "2" => Step::Train(Part::Two),
                "3" => Step::Train(Part::Three),
                "eval" => Step::Eval,
                other => {
                    return Err(PipelineError::Invalid(format!(
                        "--stages: unknown stage `{other}` (use 1, 2, 3, eval or all)"
                    )));
                }
            });
        }
        steps.sort();
        steps.dedup();
        Ok(steps)
    }
}

/// How [`train`] treats a run directory that already holds a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// Start a new run; a directory that holds what the steps would write is refused.
    New,
    /// Continue the run in the directory (`--resume`): saved stages are kept, an interrupted
    /// one continues from its last checkpoint.
    Resume,
    /// Remove what the steps would write first (`--overwrite`): with Stage I the whole run,
    /// otherwise the outputs of the stages asked for and of the later stages.
    Overwrite,
}

/// The run directory of the main job when none is given: `runs/<preset>-<task or dataset>`,
/// with `-<method>` for a method other than ActGaze.
pub fn default_run_dir(cfg: &ExperimentConfig) -> PathBuf {
    let method = match cfg.method {
        Method::Actgaze => String::new(),
        other => format!("-{}", other.as_str()),
    };
    let data = match &cfg.data.source {
        Some(dir) => dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "dataset".into()),
        None => cfg.task.to_string(),
    };
    PathBuf::from("runs").join(format!("{}-{data}{method}", cfg.name))
}

/// Writes the run's loss-curve plots (`loss-<stage>.svg`); a failure is reported, not fatal.
pub fn loss_curves(dir: &Path) {
    match actgaze_eval::plot::write_loss_curves(dir) {
        Ok(files) if !files.is_empty() => tracing::info!(
            "loss curves: {}",
            files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        Ok(_) => {}
        Err(e) => tracing::warn!("warning: no loss-curve plots for {}: {e}", dir.display()),
    }
}

/// The main job: the recipe's training parts among `steps` into `out`, then (with
/// [`Step::Eval`]) the report: S_GT and paired success on the simulator, or on a foreign
/// dataset the held-out validation loss and heatmaps; then the loss curves. The job holds
/// `out`'s lock throughout ([`crate::own_dir`]); `start` says what happens to a run already
/// there.
///
/// # Errors
/// [`PipelineError::Dir`] for a directory that holds what `steps` would write, unless `start`
/// resumes or overwrites it; a directory another job holds; config, data, training,
/// evaluation and I/O errors.
pub fn train(
    cfg: ExperimentConfig,
    out: &Path,
    steps: &[Step],
    start: Start,
    compute: &Compute,
) -> Result<()> {
    let started = Instant::now();
    let _lock = crate::own_dir(out)?;
    let parts = training_parts(steps);
    match (start, existing_run(&cfg, out, &parts)) {
        (Start::New, Some(found)) => {
            return Err(PipelineError::Dir {
                path: out.to_path_buf(),
                reason: format!(
                    "holds a run ({found}); pass --resume to continue it, or --overwrite to \
                     remove it and train again"
                ),
            });
        }
        (Start::Overwrite, Some(_)) => {
            let removed = remove_run(&cfg, out, &parts)?;
            tracing::info!(
                "overwrite: removed {removed} files of the old run in {}",
                out.display()
            );
        }
        _ => {}
    }
    let resume = start == Start::Resume;
    tracing::info!(
        "run: {} (task {}, preset {})",
        out.display(),
        cfg.task,
        cfg.name
    );
    let verbose = true;
    let mut ctx = TrainContext::prepare(
        cfg.clone(),
        out,
        compute.device.clone(),
        &compute.run_info(),
        resume,
        verbose,
    )?;
    recipe::train(&mut ctx, &parts)?;
    if steps.contains(&Step::Eval) && !ctx.source.simulated() {
        dataset_report(&ctx, out, compute)?;
    } else if steps.contains(&Step::Eval) {
        if resume && out.join("report.json").is_file() {
            tracing::info!(
                "eval: {} exists, skipped",
                out.join("report.json").display()
            );
        } else {
            let seeds = actgaze_sim::eval_seeds(cfg.eval.seed_start, cfg.eval.episodes)?;
            tracing::info!("");
            report(out, Condition::Clean, &seeds, None, compute)?;
        }
    }
    loss_curves(out);
    tracing::info!("done in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}

fn training_parts(steps: &[Step]) -> Vec<Part> {
    steps
        .iter()
        .filter_map(|s| match s {
            Step::Train(p) => Some(*p),
            Step::Eval => None,
        })
        .collect()
}

/// What in `out` training `parts` would write over: with Stage I any run at all (its
/// `config.toml`), otherwise a saved output of a stage of `parts`. `None` when nothing.
fn existing_run(cfg: &ExperimentConfig, out: &Path, parts: &[Part]) -> Option<String> {
    let run = RunLayout::new(out);
    if parts.contains(&Part::One) && run.config().is_file() {
        return Some(run.config().display().to_string());
    }
    parts
        .iter()
        .flat_map(|&p| recipe::part_stages(cfg, p))
        .map(|stage| run.checkpoint_meta(&stage.output()))
        .find(|meta| meta.is_file())
        .map(|meta| meta.display().to_string())
}

/// Removes what training `parts` would write in `out`, and what was trained from it: with
/// Stage I every entry of the run directory but its lock; otherwise, from the earliest part
/// asked for on, each stage's output checkpoint, its resume slots and its metric lines
/// (reports are kept: they are never overwritten, a new one takes the next free stem).
/// Returns the number of entries removed (output checkpoints, or with Stage I every entry).
fn remove_run(cfg: &ExperimentConfig, out: &Path, parts: &[Part]) -> Result<usize> {
    let Some(&first) = parts.iter().min() else {
        return Ok(0);
    };
    if first == Part::One {
        return remove_all_but_lock(out);
    }
    let run = RunLayout::new(out);
    let mut removed = 0;
    let later = [Part::Two, Part::Three].into_iter().filter(|&p| p >= first);
    for stage in later.flat_map(|p| recipe::part_stages(cfg, p)) {
        let name = stage.name();
        for file in [
            run.checkpoint(&stage.output()),
            run.checkpoint_meta(&stage.output()),
        ] {
            if file.is_file() {
                std::fs::remove_file(&file).io("remove", &file)?;
                removed += 1;
            }
        }
        actgaze_train::state::clear_resume(&run, &name);
        if run.metrics().is_file() {
            MetricsLog::truncate_stage_after(&run.metrics(), &name, 0)?;
        }
    }
    Ok(removed)
}

/// Removes every entry of `dir` but its lock file; returns how many.
fn remove_all_but_lock(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    for entry in std::fs::read_dir(dir).io("list", dir)? {
        let path = entry.io("list", dir)?.path();
        if path.file_name() == Some(OsStr::new(LOCK_FILE)) {
            continue;
        }
        if path.is_dir() {
            std::fs::remove_dir_all(&path).io("remove", &path)?;
        } else {
            std::fs::remove_file(&path).io("remove", &path)?;
        }
        removed += 1;
    }
    Ok(removed)
}

/// Removes, and says so, the reports under `stem` in `run` that a killed evaluation left
/// unfinished (the caller holds the directory's lock).
fn cleared_unfinished(run: &Path, stem: &str) -> Result<()> {
    for name in actgaze_eval::report::clear_unfinished(run, stem)? {
        tracing::warn!(
            "removed the unfinished report {name} in {} (its evaluation was interrupted)",
            run.display()
        );
    }
    Ok(())
}

/// The standard report of the simulator run `run` on `seeds` under `condition`, under the next
/// free stem, printed and written.
fn report(
    run: &Path,
    condition: Condition,
    seeds: &[u64],
    execute_steps: Option<usize>,
    compute: &Compute,
) -> Result<()> {
    cleared_unfinished(run, "report")?;
    let stem = free_stem(run, "report")?;
    let (report, path) = evaluate_and_report(
        run,
        &stem,
        condition,
        seeds,
        &Methods {
            execute_steps,
            ..Methods::standard(run)
        },
        &compute.device,
        compute.name,
    )?;
    tracing::info!("{}", to_markdown(&report));
    tracing::info!(
        "wrote {} (and .md, -records.json, -heatmaps/)",
        path.display()
    );
    Ok(())
}

/// The heatmap sheets' column labels: each view's name and, on a LeRobot dataset, the camera
/// feature read as that view.
fn camera_labels(ctx: &TrainContext) -> Vec<String> {
    let keys = match &ctx.source {
        DataSource::LeRobot { .. } => {
            let k = &ctx.cfg.data.lerobot;
            vec![
                k.head.as_str(),
                k.wrist_left.as_str(),
                k.wrist_right.as_str(),
            ]
        }
        DataSource::Simulator => Vec::new(),
    };
    actgaze_sim::CAMERA_NAMES
        .iter()
        .enumerate()
        .map(|(v, view)| match keys.get(v) {
            Some(key) => format!("{view}: {key}"),
            None => (*view).to_string(),
        })
        .collect()
}

/// The report of a run on a foreign LeRobot dataset: held-out validation action loss of
/// Stage I, base and ActGaze, and heatmaps of held-out frames (no S_GT, no success).
fn dataset_report(ctx: &TrainContext, out: &Path, compute: &Compute) -> Result<()> {
    let mut val_loss = Vec::new();
    for name in ["stage1", "base", "stage3"] {
        let net = ctx.load_policy(name, &compute.device)?;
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
                instruction: ep.instruction.clone(),
                mask: vec![false; actgaze_train::VIEWS * actgaze_core::PATCHES_PER_VIEW],
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let dir = match &ctx.source {
        DataSource::LeRobot { dir, .. } => dir.clone(),
        DataSource::Simulator => out.to_path_buf(),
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
        cameras: camera_labels(ctx),
        kernels: ctx.cfg.kernels,
    };
    cleared_unfinished(out, "report-dataset")?;
    let stem = free_stem(out, "report-dataset")?;
    let (report, path) =
        actgaze_eval::dataset_report::write_dataset_report(out, &stem, &input, &compute.device)?;
    tracing::info!("\n{}", actgaze_eval::dataset_report::to_markdown(&report));
    tracing::info!("wrote {} (and .md, -heatmaps/)", path.display());
    Ok(())
}

/// `cargo xtask eval`: the full report (S_GT, paired success, heatmaps, records) of a finished
/// run under a new stem beside the old reports, on `seeds` (default: the config's evaluation
/// seeds, `episodes` of them when given), and with `untrained` also the success of a freshly
/// initialized policy on the same seeds (`eval-<condition>.json`). With `execute_steps` every
/// policy executes that many actions of each chunk before replanning, whatever its checkpoint
/// says (the report records it).
///
/// # Errors
/// [`PipelineError::Dir`] for a directory without a run's config; [`PipelineError::Invalid`]
/// for `execute_steps` outside `1..=policy.chunk`; evaluation and I/O errors.
pub fn evaluate(
    run: &Path,
    condition: Condition,
    episodes: Option<usize>,
    seeds: Option<std::ops::Range<u64>>,
    execute_steps: Option<usize>,
    untrained: bool,
    compute: &Compute,
) -> Result<()> {
    let cfg =
        ExperimentConfig::load(&RunLayout::new(run).config()).map_err(|e| PipelineError::Dir {
            path: run.to_path_buf(),
            reason: format!("not a run directory: {e}"),
        })?;
    let _lock = crate::own_dir(run)?;
    if let Some(n) = execute_steps
        && !(1..=cfg.policy.chunk).contains(&n)
    {
        return Err(PipelineError::Invalid(format!(
            "--execute-steps {n}: must be in 1..={} (policy.chunk of {})",
            cfg.policy.chunk,
            run.display()
        )));
    }
    let seeds: Vec<u64> = match (seeds, episodes) {
        (Some(range), _) => actgaze_sim::eval_seeds(range.start, range.count())?,
        (None, n) => actgaze_sim::eval_seeds(cfg.eval.seed_start, n.unwrap_or(cfg.eval.episodes))?,
    };
    report(run, condition, &seeds, execute_steps, compute)?;
    if untrained {
        let report =
            actgaze_eval::success::evaluate_run(run, condition, &seeds, &compute.device, true)?;
        let path = actgaze_eval::success::write_new(run, &format!("eval-{condition}"), &report)?;
        tracing::info!("{}", actgaze_eval::success::to_markdown(&report));
        tracing::info!("wrote {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overwriting_stage_ii_removes_it_and_what_was_trained_from_it_and_keeps_the_rest() {
        let dir = std::env::temp_dir().join(format!("actgaze-overwrite-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let cfg = ExperimentConfig::default();
        let kept = [
            "stage1.safetensors",
            "stage1.json",
            "report.json",
            LOCK_FILE,
        ];
        let gone = [
            "gaze.safetensors",
            "gaze.json",
            "stage2.resume-a.json",
            "base.safetensors",
            "base.json",
            "stage3.safetensors",
            "stage3.json",
        ];
        for name in kept.iter().chain(&gone) {
            std::fs::write(dir.join(name), b"x").expect("file");
        }
        assert_eq!(
            existing_run(&cfg, &dir, &[Part::Two]),
            Some(dir.join("gaze.json").display().to_string())
        );
        let removed = remove_run(&cfg, &dir, &[Part::Two]).expect("remove");
        assert_eq!(
            removed, 6,
            "the output checkpoints of Stage II, the base and Stage III"
        );
        for name in gone {
            assert!(!dir.join(name).exists(), "{name} removed");
        }
        for name in kept {
            assert!(dir.join(name).exists(), "{name} kept");
        }
        assert_eq!(existing_run(&cfg, &dir, &[Part::Two, Part::Three]), None);
        assert_eq!(remove_run(&cfg, &dir, &[Part::One]).expect("remove all"), 3);
        assert_eq!(
            std::fs::read_dir(&dir).expect("list").count(),
            1,
            "only the lock is left"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn stages_parse() {
        assert_eq!(Step::parse_list("all").expect("valid").len(), 4);
        assert_eq!(
            Step::parse_list("3,1").expect("valid"),
            vec![Step::Train(Part::One), Step::Train(Part::Three)]
        );
        assert_eq!(
            Step::parse_list("eval, 2").expect("valid"),
            vec![Step::Train(Part::Two), Step::Eval]
        );
        let err = Step::parse_list("4").expect_err("unknown").to_string();
        assert!(err.contains("`4`"), "{err}");
    }

    #[test]
    fn the_default_run_dir_names_preset_data_and_method() {
        let mut cfg = ExperimentConfig {
            name: "quick".into(),
            ..ExperimentConfig::default()
        };
        let task = cfg.task;
        assert_eq!(
            default_run_dir(&cfg),
            PathBuf::from(format!("runs/quick-{task}"))
        );
        cfg.method = Method::CotGrounding;
        cfg.data.source = Some(PathBuf::from("/data/my_set"));
        assert_eq!(
            default_run_dir(&cfg),
            PathBuf::from(format!(
                "runs/quick-my_set-{}",
                Method::CotGrounding.as_str()
            ))
        );
    }
}
