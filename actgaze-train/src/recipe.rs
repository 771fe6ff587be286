//! Which stages a run trains, from which checkpoints, in what order: the one recipe that
//! `cargo xtask train`, `cargo xtask reproduce` and the tests run.
//!
//! [`ensure`] trains one [`Stage`] with its method on the [`crate::stage_loop`], from the
//! checkpoints the stage names ([`Stage::source`], [`Stage::head`]), unless its output is
//! already saved and the caller skips saved outputs. [`train`] runs the paper's pipeline parts
//! (`--stages 1,2,3`): perception pretraining and Stage I, Stage II, then the base continuation
//! and Stage III, which take the same number of steps.

use actgaze_core::convergence::Convergence;
use actgaze_core::{ExperimentConfig, Stage};

use crate::context::TrainContext;
use crate::error::Result;
use crate::grounding::GroundingMethod;
use crate::joint::JointMethod;
use crate::policy_stage::PolicyMethod;
use crate::pretrain::{pretrain_encoder, stage1_init};
use crate::stage_loop::{StageSummary, run, summary_of};
use crate::stage2::GazeMethod;
use crate::stage3::Alignment;

/// A part of the paper's pipeline, as `cargo xtask train --stages` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Part {
    /// Perception pretraining (when configured) and Stage I.
    One,
    /// Stage II.
    Two,
    /// The base continuation and Stage III.
    Three,
}

/// How [`ensure`] left a stage.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Trained now.
    Trained(StageSummary),
    /// Its output was saved already; the summary is read back from it.
    Saved(StageSummary),
}

impl Outcome {
    /// The stage's summary either way.
    pub fn summary(&self) -> &StageSummary {
        match self {
            Outcome::Trained(s) | Outcome::Saved(s) => s,
        }
    }
}

/// Trains `stage` of `ctx`'s run, or, with `skip_saved` and its output on disk, reads back its
/// summary. Stage I includes the perception pretraining it starts from; the joint ablation
/// starts where Stage I starts and trains for the steps Stage I took plus Stage III's, so it
/// needs the run's `stage1` checkpoint: a saved one is read, a missing one is trained first.
///
/// # Errors
/// Whatever the stage's method and checkpoints return.
pub fn ensure(ctx: &mut TrainContext, stage: Stage, skip_saved: bool) -> Result<Outcome> {
    if skip_saved && ctx.run.checkpoint_meta(&stage.output()).is_file() {
        let s = match stage {
            // Pretraining is not resumable and keeps no trainer state.
            Stage::Pretrain => StageSummary {
                stage: stage.name(),
                steps: ctx.cfg.pretrain.optim.steps,
                val_loss: f32::NAN,
                stopped_early: false,
                wall_s: 0.0,
            },
            _ => summary_of(ctx, stage)?,
        };
        ctx.say(format!(
            "{stage}: saved in {}, reused",
            ctx.run.root().display()
        ));
        return Ok(Outcome::Saved(s));
    }
    let s = match stage {
        Stage::Pretrain => pretrain_encoder(ctx)?,
        Stage::Stage1 => {
            let init = stage1_init(ctx)?;
            run(ctx, &mut PolicyMethod::stage1(ctx, init))?
        }
        Stage::Base => run(ctx, &mut PolicyMethod::base(ctx))?,
        Stage::Gaze { .. } | Stage::GazeActionOnly => run(ctx, &mut GazeMethod::new(ctx, stage)?)?,
        Stage::Refine { .. } => {
            let align = Alignment::load(ctx, &stage.head(), &stage.source())?;
            run(ctx, &mut PolicyMethod::refine(ctx, stage, &align))?
        }
        Stage::Joint => {
            // The staged policy's budget: the steps this run's Stage I took (saved here, or
            // trained here first), not its cap.
            let stage1 = ensure(ctx, Stage::Stage1, true)?.summary().steps;
            let init = stage1_init(ctx)?;
            run(ctx, &mut JointMethod::new(ctx, init, stage1)?)?
        }
        Stage::GroundingHead { .. } => run(ctx, &mut GroundingMethod::new(ctx, stage)?)?,
        Stage::Grounding { kind, labels } => {
            // The head phase first, reused when saved (the baseline's Stage II).
            ensure(ctx, Stage::GroundingHead { kind, labels }, true)?;
            run(ctx, &mut GroundingMethod::new(ctx, stage)?)?
        }
    };
    ctx.say(line(&s));
    Ok(Outcome::Trained(s))
}

/// Runs `parts` of the pipeline in order; with `ctx.resume` a stage whose output is saved is
/// skipped, never retrained over its output, and an interrupted stage continues from its slot.
///
/// # Errors
/// See [`ensure`].
pub fn train(ctx: &mut TrainContext, parts: &[Part]) -> Result<()> {
    let skip = ctx.resume;
    for part in parts {
        match part {
            Part::One => {
                let stage1 = ensure(ctx, Stage::Stage1, skip)?;
                ctx.say(stage1_convergence(ctx, stage1.summary()).line());
            }
            Part::Two => match ctx.cfg.method.grounding() {
                None => {
                    ensure(ctx, Stage::Gaze { round: 1 }, skip)?;
                    if let Some(t) = crate::teacher::ensure_ceiling(ctx)? {
                        ctx.say(format!(
                            "teacher: S_GT dense {:.4}, Stage II's sampled targets {:.4} \
                                 (chance {:.4}; {} frames, {:.0} s), sampled blocks hold a \
                                 relevant one in {:.0} % of views, split-half r {:.2}",
                            t.dense,
                            t.sampled,
                            t.chance,
                            t.frames,
                            t.wall_s,
                            100.0 * t.sampled_holds_relevant,
                            t.split_half
                        ));
                    }
                }
                Some(kind) => ctx.say(format!(
                    "stage2: skipped, {} has no gaze head",
                    kind.title()
                )),
            },
            Part::Three => {
                let base = ensure(ctx, Stage::Base, skip)?;
                let refined = ensure(ctx, method_stage(ctx), skip)?;
                let (b, r) = (base.summary(), refined.summary());
                ctx.say(format!(
                    "{}: {} steps against base's {}, validation action loss change {:+.5}",
                    r.stage,
                    r.steps,
                    b.steps,
                    r.val_loss - b.val_loss
                ));
            }
        }
    }
    Ok(())
}

/// The stage that trains `ctx`'s `method` after Stage I and Stage II: Stage III for ActGaze,
/// else the grounding baseline with `grounding.labels`.
pub fn method_stage(ctx: &TrainContext) -> Stage {
    method_stage_of(&ctx.cfg)
}

fn method_stage_of(cfg: &ExperimentConfig) -> Stage {
    match cfg.method.grounding() {
        None => Stage::Refine { round: 1 },
        Some(kind) => Stage::Grounding {
            kind,
            labels: cfg.grounding.labels,
        },
    }
}

/// The stages whose outputs [`train`] writes for `part` under `cfg`: what a new run into a
/// directory would write over.
pub fn part_stages(cfg: &ExperimentConfig, part: Part) -> Vec<Stage> {
    match part {
        Part::One if cfg.pretrain.optim.steps > 0 => vec![Stage::Pretrain, Stage::Stage1],
        Part::One => vec![Stage::Stage1],
        Part::Two if cfg.method.grounding().is_some() => Vec::new(),
        Part::Two => vec![Stage::Gaze { round: 1 }],
        Part::Three => match method_stage_of(cfg) {
            Stage::Grounding { kind, labels } => vec![
                Stage::Base,
                Stage::GroundingHead { kind, labels },
                Stage::Grounding { kind, labels },
            ],
            stage => vec![Stage::Base, stage],
        },
    }
}

/// Stage I's convergence in `ctx`'s run: from its validation curve in `metrics.jsonl`, or from
/// `summary` (steps and final validation loss, no slope) when the run holds no curve (its
/// Stage I was copied from another run). The report carries the same
/// (`actgaze_eval::report::Report::stage1_convergence`).
pub fn stage1_convergence(ctx: &TrainContext, summary: &StageSummary) -> Convergence {
    let (eps, cap) = (ctx.cfg.stage1.eps_act, ctx.cfg.stage1.optim.steps);
    Convergence::of_run(&ctx.run, eps, cap).unwrap_or_else(|| {
        Convergence::from_final(summary.steps, f64::from(summary.val_loss), eps, cap)
    })
}

/// The line a finished stage prints.
pub fn line(s: &StageSummary) -> String {
    format!(
        "{}: {} steps, validation loss {:.5}{} ({:.0} s)",
        s.stage,
        s.steps,
        s.val_loss,
        if s.stopped_early {
            " (below eps_act)"
        } else {
            ""
        },
        s.wall_s
    )
}
