//! One experiment of the reproduction (`cargo xtask reproduce --only <id>`, what the
//! scheduler's children run): trained through the recipe, evaluated, and marked done.

use std::path::Path;
use std::time::Instant;

use actgaze_core::run::{RunLayout, write_json};
use actgaze_core::{Condition, ExperimentConfig};
use actgaze_eval::report::{Methods, evaluate_and_report, to_markdown};
use actgaze_eval::reproduction::{Done, Experiment, is_done, marker, plan};
use actgaze_train::TrainContext;
use actgaze_train::recipe;

use crate::Compute;
use crate::error::{PipelineError, Result};
use crate::main_job::{Start, Step, loss_curves, train};

/// Runs experiment `id` of `cfg`'s plan into its directory under `out`, in this process, and
/// writes its done marker. Finished parts (checkpoints, reports) are kept, so a rerun resumes.
///
/// # Errors
/// [`PipelineError::Invalid`] for an id not in the plan or an experiment whose dependencies
/// have not finished; training, evaluation and I/O errors.
pub fn run_experiment(
    cfg: &ExperimentConfig,
    out: &Path,
    id: &str,
    compute: &Compute,
) -> Result<()> {
    let started = Instant::now();
    let Some(exp) = plan(cfg).into_iter().find(|e| e.id() == id) else {
        return Err(PipelineError::Invalid(format!(
            "--only {id}: no such experiment (the plan has {})",
            plan(cfg)
                .iter()
                .map(Experiment::id)
                .collect::<Vec<_>>()
                .join(", ")
        )));
    };
    for d in exp.deps(cfg) {
        if !is_done(out, &d) {
            return Err(PipelineError::Invalid(format!(
                "{id} needs {d}, which has not finished"
            )));
        }
    }
    tracing::info!("{}", compute.banner());
    let c = exp.config(cfg);
    let dir = exp.run_dir(cfg, out);
    // The main experiment's training holds its directory itself, and the robustness
    // experiments share the finished main run's directory (each its own report stem, several
    // at once); every other experiment holds its directory here.
    let _lock = match exp {
        Experiment::Main(_) | Experiment::Robust(_) => None,
        _ => Some(crate::own_dir(&dir)?),
    };
    if let Experiment::Main(_) = exp {
        train(c.clone(), &dir, &Step::ALL, Start::Resume, compute)?;
    } else if !exp.stages().is_empty() {
        let (resume, verbose) = (true, true);
        let mut ctx = TrainContext::prepare(
            c.clone(),
            &dir,
            compute.device.clone(),
            &compute.run_info(),
            resume,
            verbose,
        )?;
        let main = RunLayout::new(out.join(Experiment::Main(exp.task(cfg)).id()));
        for inherit in exp.inherits() {
            if inherit.required || main.checkpoint_meta(&inherit.from).is_file() {
                ctx.run
                    .copy_checkpoint_from(&main, &inherit.from, &inherit.to)?;
            }
        }
        // A stage whose checkpoint an earlier try saved is not trained again.
        let skip_saved = true;
        for stage in exp.stages() {
            recipe::ensure(&mut ctx, stage, skip_saved)?;
        }
    }
    if let Some(methods) = exp.methods(&dir) {
        report(
            &dir,
            &exp.report_stem(),
            exp.condition(),
            &c,
            &methods,
            compute,
        )?;
    }
    if !matches!(exp, Experiment::Robust(_)) {
        loss_curves(&dir);
    }
    write_json(
        &marker(out, id),
        &Done {
            id: id.to_string(),
            wall_s: started.elapsed().as_secs_f64(),
            backend: compute.name.into(),
        },
    )?;
    tracing::info!("{id}: done in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// The experiment's report `stem` in `dir`, unless it exists.
fn report(
    dir: &Path,
    stem: &str,
    condition: Condition,
    cfg: &ExperimentConfig,
    methods: &Methods,
    compute: &Compute,
) -> Result<()> {
    if dir.join(format!("{stem}.json")).is_file() {
        return Ok(());
    }
    let seeds = actgaze_sim::eval_seeds(cfg.eval.seed_start, cfg.eval.episodes)?;
    let (r, path) = evaluate_and_report(
        dir,
        stem,
        condition,
        &seeds,
        methods,
        &compute.device,
        compute.name,
    )?;
    tracing::info!("{}", to_markdown(&r));
    tracing::info!("wrote {}", path.display());
    Ok(())
}
