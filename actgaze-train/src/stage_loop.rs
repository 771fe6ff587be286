//! The one training loop of every stage.
//!
//! [`run`] owns what all stages share: the start or resume from the newest slot, the progress
//! bar, the metric lines, validation every `val_every` steps, the stopping rule, the alternating
//! resume checkpoints, the test hook that interrupts after a checkpoint, the saved output and
//! the summary. A training method supplies only what differs, as a [`Method`]: how its models
//! start, one optimization step on a sampled batch, its validation, and how its models are saved.
//! A new training method is one new [`Method::step`], not a new loop.
//!
//! Every step draws its frames first from the stage's generator, then whatever the method draws
//! (flow samples, candidates), so a resumed stage continues the same random streams.

use std::time::Instant;

use actgaze_core::Stage;
use actgaze_core::config::OptimConfig;
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::data::FrameRef;
use crate::error::{Result, TrainError};
use crate::grads::clip_global_norm;
use crate::metrics::MetricLine;
use crate::schedule::learning_rate;
use crate::state::{
    RngState, Saver, Start, TrainerState, clear_resume, other_slot, save_output, save_resume,
};

/// The AdamW optimizer of a stage.
pub fn make_optimizer(cfg: &OptimConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_weight_decay(cfg.weight_decay)
        .init()
}

/// A model and its optimizer.
pub struct Trainee<M> {
    /// The model, on the training device.
    pub model: M,
    /// Its optimizer.
    pub optim: ModuleOptimizer,
}

/// The learning rate and the pre-clip gradient norm of one update.
#[derive(Debug, Clone, Copy)]
pub struct Update {
    /// Learning rate of this step (warm-up + cosine).
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

impl Update {
    /// A metric line with this update's learning rate and gradient norm.
    pub fn line(&self) -> MetricLine {
        MetricLine {
            lr: Some(self.lr),
            grad_norm: Some(self.grad_norm),
            ..MetricLine::default()
        }
    }
}

impl<M: Module> Trainee<M> {
    /// A fresh optimizer for `model`.
    pub fn new(model: M, cfg: &OptimConfig) -> Self {
        Trainee {
            model,
            optim: make_optimizer(cfg),
        }
    }

    /// Writes the model and its optimizer as resume slot `slot` of `state.stage`.
    ///
    /// # Errors
    /// Write errors naming the file.
    pub fn save_resume(
        &self,
        ctx: &TrainContext,
        saver: &impl Saver<M>,
        state: &TrainerState,
        slot: char,
    ) -> Result<()> {
        save_resume(&ctx.run, saver, &self.model, &self.optim, state, slot)
    }

    /// Saves the model (without autodiff) as the checkpoint `name` and removes the resume slots
    /// of `state.stage`.
    ///
    /// # Errors
    /// Write errors naming the file.
    pub fn save_output(
        &self,
        ctx: &TrainContext,
        name: &str,
        saver: &impl Saver<M>,
        state: &TrainerState,
    ) -> Result<()> {
        save_output(&ctx.run, name, saver, &self.model.valid(), state)?;
        clear_resume(&ctx.run, &state.stage);
        Ok(())
    }

    /// One AdamW update at `step` with `grads` clipped to `cfg.grad_clip` (global norm).
    pub fn update(
        mut self,
        grads: GradientsParams,
        step: usize,
        cfg: &OptimConfig,
    ) -> (Self, Update) {
        let (grads, grad_norm) = clip_global_norm(&self.model, grads, cfg.grad_clip);
        let lr = learning_rate(step, cfg);
        self.model = self.optim.step(lr, self.model, grads);
        (self, Update { lr, grad_norm })
    }
}

impl<M> From<Start<M>> for Begin<Trainee<M>> {
    fn from(s: Start<M>) -> Self {
        Begin {
            models: Trainee {
                model: s.model,
                optim: s.optim,
            },
            rng: s.rng,
            step: s.step,
            slot: s.slot,
            val_loss: s.val_loss,
        }
    }
}

/// Where a stage's loop begins: fresh or from a resume slot.
pub struct Begin<T> {
    /// The trained models and their optimizers.
    pub models: T,
    /// The stage's data and flow generator at `step`.
    pub rng: ChaCha8Rng,
    /// Steps already taken.
    pub step: usize,
    /// The resume slot the next checkpoint goes to.
    pub slot: char,
    /// The last validation loss, when resumed.
    pub val_loss: Option<f32>,
}

/// What one step reports.
#[derive(Debug, Clone, Default)]
pub struct StepOutput {
    /// The stage's training loss (`loss` in `metrics.jsonl`).
    pub loss: f32,
    /// The other fields of the step's metric line (learning rate, gradient norm, terms); the
    /// loop sets `stage`, `step`, `loss` and the validation fields.
    pub line: MetricLine,
    /// The progress bar's message.
    pub message: String,
}

/// The step being taken, for a method's [`Method::step`].
pub struct StepAt<'a> {
    /// The run.
    pub ctx: &'a TrainContext,
    /// The stage.
    pub stage: Stage,
    /// Steps completed before this one.
    pub step: usize,
    /// The batch's frames (drawn by the loop).
    pub frames: &'a [FrameRef],
}

impl StepAt<'_> {
    /// `Ok` for a finite `value`, else [`TrainError::NonFinite`] naming the stage, the step and
    /// the batch's frames.
    ///
    /// # Errors
    /// See above.
    pub fn finite(&self, what: &'static str, value: f32) -> Result<()> {
        if value.is_finite() {
            return Ok(());
        }
        Err(TrainError::NonFinite {
            what,
            value,
            stage: self.stage.name(),
            step: self.step,
            frames: self.ctx.data.describe(self.frames),
        })
    }
}

/// A validation pass: the loss the stage reports, and pretraining's keypoint loss.
#[derive(Debug, Clone, Default)]
pub struct Validated {
    /// `val_loss` in `metrics.jsonl`, and the summary's.
    pub loss: f32,
    /// `val_keypoint_loss` (pretraining).
    pub keypoint_loss: Option<f64>,
    /// `val_sgt` (Stage II).
    pub sgt: Option<f64>,
}

impl From<f32> for Validated {
    fn from(loss: f32) -> Self {
        Validated {
            loss,
            keypoint_loss: None,
            sgt: None,
        }
    }
}

/// One training method: what a stage trains and how, plugged into [`run`].
pub trait Method {
    /// The models the loop carries from step to step, with their optimizers.
    type Models;

    /// The stage: its metric name, resume slots and output.
    fn stage(&self) -> Stage;

    /// The step count, batch size and validation and checkpoint cadence.
    fn optim(&self) -> &OptimConfig;

    /// The models at the loop's start: fresh (from the stage's seeds) or from the newest resume
    /// slot when the run resumes.
    ///
    /// # Errors
    /// Resume-slot, checkpoint and model errors.
    fn start(&mut self, ctx: &mut TrainContext) -> Result<Begin<Self::Models>>;

    /// One optimization step on the batch `at.frames`.
    ///
    /// # Errors
    /// Data, model and non-finite-loss errors.
    fn step(
        &mut self,
        at: &StepAt<'_>,
        models: Self::Models,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Self::Models, StepOutput)>;

    /// The validation pass.
    ///
    /// # Errors
    /// Data and model errors.
    fn validate(&self, ctx: &TrainContext, models: &Self::Models) -> Result<Validated>;

    /// Whether a validation loss ends the stage before the step cap (Stage I's `eps_act`).
    fn stop(&self, _val_loss: f32) -> bool {
        false
    }

    /// Whether the stage writes resume slots (pretraining restarts instead).
    fn resumable(&self) -> bool {
        true
    }

    /// Writes the models' resume slot `slot`.
    ///
    /// # Errors
    /// Write errors naming the file.
    fn save_resume(
        &self,
        ctx: &TrainContext,
        models: &Self::Models,
        state: &TrainerState,
        slot: char,
    ) -> Result<()>;

    /// Writes the stage's output checkpoints and removes its resume slots.
    ///
    /// # Errors
    /// Write errors naming the file.
    fn save_output(
        &self,
        ctx: &TrainContext,
        models: &Self::Models,
        state: &TrainerState,
    ) -> Result<()>;
}

/// What a finished stage reports.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageSummary {
    /// The stage's name.
    pub stage: String,
    /// Optimization steps taken in total.
    pub steps: usize,
    /// Final validation loss.
    pub val_loss: f32,
    /// Whether the stopping rule (`eps_act`) ended the stage before the cap.
    pub stopped_early: bool,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// The summary of a stage output saved earlier (read from its checkpoint JSON's trainer state),
/// for pipelines that skip finished stages.
///
/// # Errors
/// [`TrainError::Resume`] when the JSON is unreadable or has no trainer state.
pub fn summary_of(ctx: &TrainContext, stage: Stage) -> Result<StageSummary> {
    let meta = ctx.run.checkpoint_meta(&stage.output());
    let bad = |reason: String| TrainError::Resume {
        path: meta.clone(),
        reason,
    };
    let value: serde_json::Value =
        actgaze_core::run::read_json(&meta).map_err(|e| bad(e.to_string()))?;
    let extra: crate::state::Extra = value
        .get("extra")
        .cloned()
        .and_then(|e| serde_json::from_value(e).ok())
        .unwrap_or_default();
    let state = TrainerState::from_extra(&extra)
        .ok_or_else(|| bad("no trainer state in `extra`".into()))?;
    Ok(StageSummary {
        stage: stage.name(),
        steps: state.step,
        val_loss: state.val_loss.unwrap_or(f32::NAN),
        stopped_early: false,
        wall_s: 0.0,
    })
}

/// Runs `method`'s stage to its step cap (or its stopping rule) and saves its output.
///
/// # Errors
/// Whatever the method returns, checkpoint errors, and [`TrainError::Interrupted`] from the test
/// hook [`TrainContext::interrupt_after`].
pub fn run<M: Method>(ctx: &mut TrainContext, method: &mut M) -> Result<StageSummary> {
    let started = Instant::now();
    let stage = method.stage();
    let name = stage.name();
    let cfg = method.optim().clone();
    let Begin {
        mut models,
        mut rng,
        step: start,
        mut slot,
        mut val_loss,
    } = method.start(ctx)?;
    let progress = ctx.progress(&name, cfg.steps as u64, start as u64);
    let mut stopped_early = false;
    let mut step = start;
    while step < cfg.steps {
        let frames = ctx.data.sample_train(cfg.batch_size, &mut rng);
        let at = StepAt {
            ctx,
            stage,
            step,
            frames: &frames,
        };
        let (next, out) = method.step(&at, models, &mut rng)?;
        models = next;
        step += 1;
        progress.set_position(step as u64);
        progress.set_message(out.message.clone());

        let mut line = MetricLine {
            stage: name.clone(),
            step,
            loss: Some(f64::from(out.loss)),
            ..out.line
        };
        if step % cfg.val_every == 0 || step == cfg.steps {
            let v = method.validate(ctx, &models)?;
            val_loss = Some(v.loss);
            line.val_loss = Some(f64::from(v.loss));
            line.val_keypoint_loss = v.keypoint_loss;
            line.val_sgt = v.sgt;
            let mut keypoint = v
                .keypoint_loss
                .map(|k| format!(", val keypoint {k:.3} (uniform 5.545)"))
                .unwrap_or_default();
            if let Some(s) = v.sgt {
                keypoint.push_str(&format!(", val S_GT {s:.4}"));
            }
            ctx.line(
                &progress,
                format!(
                    "{name} step {step}: {}, val {:.4}{keypoint}",
                    out.message, v.loss
                ),
            );
            stopped_early = method.stop(v.loss);
        }
        ctx.metrics.log(&line)?;
        let done = stopped_early || step == cfg.steps;
        if method.resumable() && !done && step % cfg.checkpoint_every == 0 {
            let state = trainer_state(&name, step, false, &rng, val_loss);
            method.save_resume(ctx, &models, &state, slot)?;
            slot = other_slot(slot);
            if ctx.interrupt_after == Some(step) {
                return Err(TrainError::Interrupted { stage: name, step });
            }
        }
        if stopped_early {
            ctx.line(
                &progress,
                format!("{name}: validation loss below eps_act at step {step}"),
            );
            break;
        }
    }
    progress.finish_and_clear();
    let val_loss = match val_loss {
        Some(v) => v,
        None => method.validate(ctx, &models)?.loss,
    };
    let state = trainer_state(&name, step, true, &rng, Some(val_loss));
    method.save_output(ctx, &models, &state)?;
    Ok(StageSummary {
        stage: name,
        steps: step,
        val_loss,
        stopped_early,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

fn trainer_state(
    stage: &str,
    step: usize,
    done: bool,
    rng: &ChaCha8Rng,
    val_loss: Option<f32>,
) -> TrainerState {
    TrainerState {
        stage: stage.to_string(),
        step,
        done,
        rng: RngState::capture(rng),
        val_loss,
        optim_sha256: None,
    }
}
