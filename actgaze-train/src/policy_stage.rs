//! The policy training loop of all three policy stages:
//!
//! - **Stage I** (`stage1`): policy initialization from scratch with `L_act`, stopped by the
//!   validation action loss `eps_act` or the step cap.
//! - **Base continuation** (`base`): Stage I's policy trained further with `L_act` alone, with
//!   Stage III's optimizer settings and step count, so base and ActGaze see the same number of
//!   optimization steps (the paper's fair-comparison protocol).
//! - **Stage III** (`stage3`, gaze-to-action refinement, the paper's policy_refinement equation):
//!   the policy re-initialized from Stage I, trained with
//!   `L_refine = L_act + lambda_align * ||alpha - g_hat||^2`, where `g_hat` is the frozen gaze
//!   head's map on the frozen Stage I policy's vision tokens and `alpha` the refined policy's
//!   action-to-vision attention, both normalized over all valid patches; with PCGrad on, the two
//!   terms' gradients come from two forward/backward passes (burn has no `retain_graph`) and
//!   are combined by [`crate::pcgrad::pcgrad`].
//!
//! One step: sample frames, draw `(t, noise)`, losses, backward, global-norm clip, AdamW with
//! warm-up + cosine learning rate. A non-finite loss stops the run with the step and the batch's
//! frames named.

use std::time::Instant;

use actgaze_core::config::OptimConfig;
use actgaze_gaze::{GazeHead, GazeInput};
use actgaze_policy::{
    CheckpointContents, FlowSample, LanguageTokens, Observation, PolicyNet, PolicyNetConfig,
    TokenObservation,
};
use burn::module::Module;
use burn::optim::{AdamWConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::error::{Result, TrainError};
use crate::grads::clip_global_norm;
use crate::parallel::refine_grads;
use crate::schedule::learning_rate;
use crate::state::{
    PolicySaver, RngState, Start, TrainerState, clear_resume, other_slot, save_output, save_resume,
    start_or_resume,
};

/// Validation frames per pass (spread evenly over the validation episodes).
pub const VAL_FRAMES: usize = 128;

/// Where a policy stage starts.
#[derive(Debug, Clone)]
pub enum PolicyInit {
    /// Fresh weights from the config's seed.
    Scratch,
    /// The weights of a saved stage output (e.g. `stage1`).
    From(String),
}

/// What a finished policy stage reports.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageSummary {
    /// The stage.
    pub stage: String,
    /// Optimization steps taken in total.
    pub steps: usize,
    /// Final validation action loss.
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
pub fn summary_of(ctx: &TrainContext, name: &str) -> Result<StageSummary> {
    let meta = ctx.run.checkpoint_meta(name);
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
        stage: name.to_string(),
        steps: state.step,
        val_loss: state.val_loss.unwrap_or(f32::NAN),
        stopped_early: false,
        wall_s: 0.0,
    })
}

/// The AdamW optimizer of a stage.
pub fn make_optimizer(cfg: &OptimConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_weight_decay(cfg.weight_decay)
        .init()
}

/// The mean validation action loss of `net` over the fixed validation frames, under a fixed
/// `(t, noise)` draw so that values are comparable across steps and runs.
///
/// # Errors
/// Batch or loss errors.
pub fn validation_loss(ctx: &TrainContext, net: &PolicyNet) -> Result<f32> {
    let frames = ctx.data.val_subset(VAL_FRAMES);
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.cfg.seed ^ 0x5EED_0000_0000_0001);
    let mut total = 0.0f64;
    for chunk in frames.chunks(32) {
        let batch = ctx.data.batch(chunk, &ctx.device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut rng)?;
        let loss = net.loss(&batch.obs, &flow)?;
        let values = loss
            .per_sample
            .try_into_vec_as::<f32>()
            .expect("f32 losses");
        total += values.iter().map(|&v| v as f64).sum::<f64>();
    }
    Ok((total / frames.len().max(1) as f64) as f32)
}

pub(crate) fn check_finite(
    what: &'static str,
    value: f32,
    stage: &str,
    step: usize,
    ctx: &TrainContext,
    frames: &[crate::data::FrameRef],
) -> Result<()> {
    if value.is_finite() {
        return Ok(());
    }
    Err(TrainError::NonFinite {
        what,
        value,
        stage: stage.to_string(),
        step,
        frames: ctx.data.describe(frames),
    })
}

/// The checkpoint contents of this run's policy (config, tokenizer, statistics).
pub fn policy_contents(ctx: &TrainContext, config: &PolicyNetConfig) -> CheckpointContents {
    CheckpointContents {
        config: config.clone(),
        tokenizer: ctx.data.tokenizer.clone(),
        norm: ctx.data.norm.clone(),
        extra: Default::default(),
    }
}

/// The gaze guidance of Stage III.
pub struct Alignment {
    /// The frozen gaze head (inference device).
    pub head: GazeHead,
    /// The frozen Stage I policy whose vision tokens and context the head reads (inference).
    pub frozen: PolicyNet,
    /// `lambda_align`.
    pub lambda: f32,
    /// Combine the two gradients with PCGrad (else: backward of the weighted sum).
    pub pcgrad: bool,
}

impl Alignment {
    /// Stage III's guidance of a run: the saved gaze head `head`, the saved policy `frozen`
    /// whose tokens it reads, and `[stage3]`'s `lambda_align` and `pcgrad`.
    ///
    /// # Errors
    /// Checkpoint errors naming the file.
    pub fn load(ctx: &TrainContext, head: &str, frozen: &str) -> Result<Alignment> {
        Ok(Alignment {
            head: actgaze_gaze::load_gaze_head(
                &ctx.run.checkpoint(head),
                &ctx.run.checkpoint_meta(head),
                &ctx.device,
            )?
            .0,
            frozen: ctx.load_policy(frozen, &ctx.device)?,
            lambda: ctx.cfg.stage3.lambda_align,
            pcgrad: ctx.cfg.stage3.pcgrad,
        })
    }

    /// `g_hat` `[B, V * 256]` of a training batch, computed on the inference device and returned
    /// as a constant on `device`.
    ///
    /// # Errors
    /// Policy and gaze errors.
    pub fn g_hat(&self, obs: &Observation, device: &Device) -> Result<Tensor<2>> {
        let images = obs.images.clone().without_autodiff();
        let tokens = self.frozen.encode_vision(images)?;
        let inner = TokenObservation {
            vision_tokens: tokens.clone(),
            state: obs.state.clone().without_autodiff(),
            language: LanguageTokens {
                ids: obs.language.ids.clone().without_autodiff(),
                padding: obs.language.padding.clone().without_autodiff(),
            },
        };
        let context = self.frozen.prefix_from_tokens(&inner)?.context();
        let g = self.head.forward(GazeInput::new(tokens, context))?.g_hat;
        Ok(g.to_device(device).detach())
    }
}

/// `net` with its ViT fixed when `stage1.freeze_vision` is on: no gradient reaches the ViT, so
/// the optimizer never moves it (and autodiff does not track its forward pass).
pub(crate) fn frozen_vision(ctx: &TrainContext, mut net: PolicyNet) -> PolicyNet {
    if ctx.cfg.stage1.freeze_vision {
        net.prefix.vit = net.prefix.vit.no_grad();
    }
    net
}

/// Trains a policy: Stage I (`stage1`, `eps_act` stopping, `align = None`), the base
/// continuation (`base`, `align = None`) or Stage III (`stage3`, with `align`).
///
/// # Errors
/// Data, model, checkpoint and non-finite-loss errors.
pub fn train_policy(
    ctx: &mut TrainContext,
    stage: &str,
    optim_cfg: &OptimConfig,
    init: PolicyInit,
    eps_act: Option<f32>,
    align: Option<&Alignment>,
) -> Result<StageSummary> {
    let started = Instant::now();
    let train_device = ctx.device.clone().autodiff();
    let net_config = ctx.policy_config();
    let saver = PolicySaver(policy_contents(ctx, &net_config));
    let stage_seed = ctx.cfg.seed.wrapping_add(match stage {
        "stage1" => 1,
        "base" => 2,
        _ => 3,
    });

    let Start {
        model: mut net,
        mut optim,
        mut rng,
        step: start,
        mut slot,
        mut val_loss,
    } = start_or_resume(
        ctx,
        &saver,
        stage,
        || make_optimizer(optim_cfg),
        &train_device,
        |ctx| {
            let net = match &init {
                PolicyInit::Scratch => {
                    train_device.seed(stage_seed);
                    net_config.init(&train_device)?
                }
                PolicyInit::From(name) => ctx.load_policy(name, &train_device)?,
            };
            Ok((net, ChaCha8Rng::seed_from_u64(stage_seed)))
        },
    )?;

    net = frozen_vision(ctx, net);
    let progress = ctx.progress(stage, optim_cfg.steps as u64, start as u64);
    let mut stopped_early = false;
    let mut step = start;
    while step < optim_cfg.steps {
        let frames = ctx.data.sample_train(optim_cfg.batch_size, &mut rng);
        let batch = ctx.data.batch(&frames, &train_device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut rng)?;
        let (grads, value, extra) = match align {
            None => {
                let (grads, value) =
                    crate::parallel::action_grads(&net, &batch.obs, &flow, optim_cfg.shards)?;
                check_finite("action loss", value, stage, step, ctx, &frames)?;
                (grads, value, Vec::new())
            }
            Some(a) => {
                let g_hat = a.g_hat(&batch.obs, &train_device)?;
                let s = refine_grads(
                    &net,
                    &batch.obs,
                    &flow,
                    g_hat,
                    a.lambda,
                    a.pcgrad,
                    optim_cfg.shards,
                )?;
                check_finite("action loss", s.act, stage, step, ctx, &frames)?;
                check_finite("alignment loss", s.align, stage, step, ctx, &frames)?;
                let mut extra = vec![("align_loss", s.align as f64)];
                if let Some(c) = s.cosine {
                    extra.push(("grad_cosine", c));
                }
                (s.grads, s.act, extra)
            }
        };
        let (grads, grad_norm) = clip_global_norm(&net, grads, optim_cfg.grad_clip);
        let lr = learning_rate(step, optim_cfg);
        net = optim.step(lr, net, grads);
        step += 1;
        progress.set_position(step as u64);
        progress.set_message(format!("loss {value:.4}"));

        let mut record = vec![("loss", value as f64), ("lr", lr), ("grad_norm", grad_norm)];
        record.extend(extra);
        let validate = step % optim_cfg.val_every == 0 || step == optim_cfg.steps;
        if validate {
            let v = validation_loss(ctx, &net.valid())?;
            val_loss = Some(v);
            record.push(("val_loss", v as f64));
            ctx.line(
                &progress,
                format!("{stage} step {step}: loss {value:.4}, val {v:.4}"),
            );
            if eps_act.is_some_and(|eps| v < eps) {
                stopped_early = true;
            }
        }
        ctx.metrics.log(stage, step, &record)?;
        let done = stopped_early || step == optim_cfg.steps;
        if !done && step % optim_cfg.checkpoint_every == 0 {
            let state = TrainerState {
                stage: stage.to_string(),
                step,
                done: false,
                rng: RngState::capture(&rng),
                val_loss,
                optim_sha256: None,
            };
            save_resume(&ctx.run, &saver, &net, &optim, &state, slot)?;
            slot = other_slot(slot);
            if ctx.interrupt_after == Some(step) {
                return Err(TrainError::Interrupted {
                    stage: stage.to_string(),
                    step,
                });
            }
        }
        if stopped_early {
            progress.println(format!(
                "{stage}: validation loss below eps_act at step {step}"
            ));
            break;
        }
    }
    progress.finish_and_clear();
    let val_loss = match val_loss {
        Some(v) => v,
        None => validation_loss(ctx, &net.valid())?,
    };
    let state = TrainerState {
        stage: stage.to_string(),
        step,
        done: true,
        rng: RngState::capture(&rng),
        val_loss: Some(val_loss),
        optim_sha256: None,
    };
    save_output(&ctx.run, stage, &saver, &net.valid(), &state)?;
    clear_resume(&ctx.run, stage);
    Ok(StageSummary {
        stage: stage.to_string(),
        steps: step,
        val_loss,
        stopped_early,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
