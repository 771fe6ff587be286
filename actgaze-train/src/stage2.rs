//! Stage II, action-to-gaze distillation: the Stage I policy is frozen (evaluated on the
//! inference device, no autodiff, so its weights cannot change) and a gaze head `G_phi` is
//! trained from scratch on the counterfactual relevance of each batch ([`crate::relevance`]):
//! `L_gaze = - sum_v w_{t,v} sum_k q_{t,v,k} log q_hat_{t,v,k}` plus the camera-mass term.

use std::time::Instant;

use actgaze_gaze::{
    GazeHead, GazeHeadConfig, GazeInput, GazeLossConfig, GazeLossInput, GazeTargets,
    SampledCandidates,
};
use actgaze_policy::{FlowSample, PolicyNet};
use burn::module::Module;
use burn::optim::GradientsParams;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::data::FrameRef;
use crate::error::{Result, TrainError};
use crate::grads::clip_global_norm;
use crate::policy_stage::{StageSummary, make_optimizer};
use crate::relevance::{InterventionSpec, Relevance, estimate};
use crate::schedule::learning_rate;
use crate::state::{
    GazeSaver, RngState, Start, TrainerState, clear_resume, other_slot, save_output, save_resume,
    start_or_resume,
};

/// Frames of the fixed validation batch of Stage II.
pub const VAL_FRAMES: usize = 32;

/// The gaze head configuration of a run (token width and context from the policy).
pub fn head_config(ctx: &TrainContext) -> GazeHeadConfig {
    let d = ctx.cfg.vision.d_model;
    GazeHeadConfig::from_core(&ctx.cfg.gaze, d, 2 * d, crate::VIEWS)
}

/// The intervention settings of a run.
///
/// # Errors
/// Core errors for an invalid candidate set.
pub fn intervention_spec(ctx: &TrainContext) -> Result<InterventionSpec> {
    InterventionSpec::from_config(
        &ctx.cfg.gaze,
        ctx.cfg.sim.image_side,
        ctx.data.mean_colour(),
    )
}

/// One batch's relevance, with the frozen policy's context vector for the head.
pub struct RelevanceBatch {
    /// The relevance estimate.
    pub relevance: Relevance,
    /// Context `[B, 2D]` (pooled language and state tokens).
    pub context: burn::tensor::Tensor<2>,
}

/// Estimates the relevance of `frames` with the frozen `policy`.
///
/// # Errors
/// Data, policy and intervention errors.
pub fn relevance_batch(
    ctx: &TrainContext,
    policy: &PolicyNet,
    spec: &InterventionSpec,
    frames: &[FrameRef],
    rng: &mut ChaCha8Rng,
) -> Result<RelevanceBatch> {
    let batch = ctx.data.batch(frames, &ctx.device)?;
    let images = ctx.data.images(frames)?;
    let flows = (0..spec.draws)
        .map(|_| FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, rng))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let relevance = estimate(policy, &batch.obs, &images, &flows, spec, rng)?;
    let prefix =
        policy.prefix_from_tokens(&batch.obs.with_tokens(relevance.clean_tokens.clone()))?;
    Ok(RelevanceBatch {
        relevance,
        context: prefix.context(),
    })
}

/// The gaze loss of `head` on one relevance batch (on the head's device).
///
/// # Errors
/// Gaze errors.
pub fn gaze_loss(
    head: &GazeHead,
    spec: &InterventionSpec,
    batch: &RelevanceBatch,
    camera_mass_weight: f32,
) -> Result<actgaze_gaze::GazeLossOutput> {
    let device = head.devices().first().cloned().unwrap_or_default();
    let r = &batch.relevance;
    let tokens = r.clean_tokens.clone().to_device(&device);
    let context = batch.context.clone().to_device(&device);
    let out = head.forward(GazeInput::new(tokens, context))?;
    let candidates = SampledCandidates::new(&spec.candidates, &r.sampled)?;
    let (b, v, k) = (r.q.len(), r.q[0].len(), spec.k);
    let targets = GazeTargets::new(
        b,
        v,
        k,
        r.q.iter().flatten().flatten().copied().collect(),
        r.w.iter().flatten().copied().collect(),
    )?;
    let loss = GazeLossConfig::new()
        .with_camera_mass_weight(camera_mass_weight)
        .init()?;
    Ok(loss.forward(GazeLossInput::new(out.logits, &candidates, &targets)?)?)
}

/// The fixed validation batch of a Stage II run.
enum Validation {
    /// Relevance targets (counterfactual supervision): the gaze loss.
    Relevance(RelevanceBatch),
    /// The action-only ablation: the frozen policy's action loss on modulated tokens (batch on
    /// the inference device).
    Action(Box<crate::data::TrainBatch>, FlowSample),
}

fn scalar(t: burn::tensor::Tensor<1>) -> f32 {
    t.try_into_vec_as::<f32>().expect("f32 scalar")[0]
}

/// How a Stage II head is supervised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Supervision {
    /// The paper's Stage II: counterfactual relevance targets (`L_gaze`).
    Counterfactual,
    /// The "without counterfactual supervision" ablation: no relevance targets; the head's map
    /// rescales the frozen policy's vision tokens ([`actgaze_gaze::modulate_tokens`]:
    /// `tokens * N * g_hat`, the identity for a uniform map) and the frozen policy's action loss
    /// on the rescaled tokens is backpropagated into the head alone.
    ActionOnly,
}

/// What one Stage II run reads and writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GazeStage {
    /// The name in `metrics.jsonl` and of the resume slots (`stage2`).
    pub stage: String,
    /// The frozen policy checkpoint the head learns from (`stage1`).
    pub policy: String,
    /// The output gaze checkpoint (`gaze`).
    pub out: String,
    /// Its supervision.
    pub supervision: Supervision,
}

impl GazeStage {
    /// The paper's Stage II: `stage2`, from `stage1`, into `gaze`, counterfactual targets.
    pub fn standard() -> GazeStage {
        GazeStage {
            stage: "stage2".into(),
            policy: "stage1".into(),
            out: "gaze".into(),
            supervision: Supervision::Counterfactual,
        }
    }
}

/// One step's loss of the action-only ablation: the frozen policy's mean action loss on vision
/// tokens rescaled by the head's map, and the map's normalized entropy (1 = uniform).
///
/// The clean tokens and the context come from `frozen` on the inference device (no graph is
/// built for them: an autodiff forward that is never backpropagated keeps its graph alive);
/// `loss_policy` (the same weights on the head's device) reads the modulated tokens, so the
/// action loss reaches the head's parameters.
fn action_only_loss(
    head: &GazeHead,
    frozen: &PolicyNet,
    loss_policy: &PolicyNet,
    obs: &actgaze_policy::Observation,
    flow: &FlowSample,
) -> Result<(burn::tensor::Tensor<1>, f32)> {
    let device = obs.images.device();
    let inner = actgaze_policy::TokenObservation {
        vision_tokens: frozen.encode_vision(obs.images.clone().without_autodiff())?,
        state: obs.state.clone().without_autodiff(),
        language: actgaze_policy::LanguageTokens {
            ids: obs.language.ids.clone().without_autodiff(),
            padding: obs.language.padding.clone().without_autodiff(),
        },
    };
    let context = frozen.prefix_from_tokens(&inner)?.context();
    let tokens = inner.vision_tokens.to_device(&device).detach();
    let context = context.to_device(&device).detach();
    let g_hat = head.forward(GazeInput::new(tokens.clone(), context))?.g_hat;
    let entropy = normalized_entropy(g_hat.clone());
    let modulated = actgaze_gaze::modulate_tokens(tokens, g_hat, None)?;
    let loss = loss_policy
        .loss_from_tokens(&obs.with_tokens(modulated), flow)?
        .mean();
    Ok((loss, entropy))
}

/// Mean over the batch of `H(g) / ln N` (1 for a uniform map, 0 for a point mass).
fn normalized_entropy(g: burn::tensor::Tensor<2>) -> f32 {
    let [_, n] = g.dims();
    let rows: Vec<f32> = g.try_into_vec_as::<f32>().expect("f32 map");
    let b = rows.len() / n.max(1);
    let total: f64 = rows
        .chunks(n)
        .map(|r| {
            -r.iter()
                .filter(|&&p| p > 0.0)
                .map(|&p| p as f64 * (p as f64).ln())
                .sum::<f64>()
        })
        .sum();
    (total / b.max(1) as f64 / (n as f64).ln()) as f32
}

/// Runs Stage II: trains the gaze head on the frozen Stage I policy and saves `gaze`.
///
/// # Errors
/// Data, policy, gaze, checkpoint and non-finite-loss errors.
pub fn train_gaze(ctx: &mut TrainContext) -> Result<StageSummary> {
    train_gaze_stage(ctx, &GazeStage::standard())
}

/// Runs one Stage II as `spec` says (the standard one, a later refinement round's, or the
/// action-only ablation's) and saves the head as `spec.out`.
///
/// # Errors
/// Data, policy, gaze, checkpoint and non-finite-loss errors.
pub fn train_gaze_stage(ctx: &mut TrainContext, gs: &GazeStage) -> Result<StageSummary> {
    let stage = gs.stage.as_str();
    let started = Instant::now();
    let optim_cfg = ctx.cfg.stage2.optim.clone();
    let train_device = ctx.device.clone().autodiff();
    let policy = ctx.load_policy(&gs.policy, &ctx.device)?;
    // The ablation backpropagates through the frozen policy, so it needs it on autodiff.
    let policy_ad = match gs.supervision {
        Supervision::ActionOnly => Some(ctx.load_policy(&gs.policy, &train_device)?),
        Supervision::Counterfactual => None,
    };
    let spec = intervention_spec(ctx)?;
    let weight = ctx.cfg.gaze.camera_mass_weight;
    let saver = GazeSaver;

    let seed = ctx.cfg.seed;
    let Start {
        model: mut head,
        mut optim,
        mut rng,
        step: start,
        mut slot,
        ..
    } = start_or_resume(
        ctx,
        &saver,
        stage,
        || make_optimizer(&optim_cfg),
        &train_device,
        |ctx| {
            train_device.seed(seed.wrapping_add(20));
            let head = head_config(ctx).init(&train_device)?;
            Ok((head, ChaCha8Rng::seed_from_u64(seed.wrapping_add(21))))
        },
    )?;

    // A fixed validation batch: the same frames, candidates and (t, noise) at every pass.
    let val_frames = ctx.data.val_subset(VAL_FRAMES);
    let mut val_rng = ChaCha8Rng::seed_from_u64(ctx.cfg.seed ^ 0x5EED_0000_0000_0002);
    let val = match &policy_ad {
        None => Validation::Relevance(relevance_batch(
            ctx,
            &policy,
            &spec,
            &val_frames,
            &mut val_rng,
        )?),
        Some(_) => {
            let batch = ctx.data.batch(&val_frames, &ctx.device)?;
            let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut val_rng)?;
            Validation::Action(Box::new(batch), flow)
        }
    };
    let validate = |head: &GazeHead| -> Result<f32> {
        Ok(match &val {
            Validation::Relevance(b) => scalar(gaze_loss(&head.valid(), &spec, b, weight)?.loss),
            // All on the inference device: no graph.
            Validation::Action(b, flow) => {
                scalar(action_only_loss(&head.valid(), &policy, &policy, &b.obs, flow)?.0)
            }
        })
    };

    let progress = ctx.progress(stage, optim_cfg.steps as u64, start as u64);
    let mut step = start;
    let mut val_loss = None;
    while step < optim_cfg.steps {
        let frames = ctx.data.sample_train(optim_cfg.batch_size, &mut rng);
        let (loss, mut record) = match &policy_ad {
            None => {
                let batch = relevance_batch(ctx, &policy, &spec, &frames, &mut rng)?;
                let out = gaze_loss(&head, &spec, &batch, weight)?;
                let clean: f32 = batch.relevance.clean_loss.iter().sum::<f32>()
                    / batch.relevance.clean_loss.len() as f32;
                let record = vec![
                    ("candidate_term", scalar(out.candidate_term) as f64),
                    ("camera_term", scalar(out.camera_term) as f64),
                    ("clean_action_loss", clean as f64),
                ];
                (out.loss, record)
            }
            Some(p) => {
                let batch = ctx.data.batch(&frames, &train_device)?;
                let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut rng)?;
                let (loss, entropy) = action_only_loss(&head, &policy, p, &batch.obs, &flow)?;
                (loss, vec![("gaze_entropy", entropy as f64)])
            }
        };
        let value = scalar(loss.clone());
        if !value.is_finite() {
            return Err(TrainError::NonFinite {
                what: "gaze loss",
                value,
                stage: stage.to_string(),
                step,
                frames: ctx.data.describe(&frames),
            });
        }
        let grads = GradientsParams::from_grads(loss.backward(), &head);
        let (grads, grad_norm) = clip_global_norm(&head, grads, optim_cfg.grad_clip);
        let lr = learning_rate(step, &optim_cfg);
        head = optim.step(lr, head, grads);
        step += 1;
        progress.set_position(step as u64);
        progress.set_message(format!("gaze loss {value:.4}"));
        record.splice(0..0, [("loss", value as f64)]);
        record.extend([("lr", lr), ("grad_norm", grad_norm)]);
        if step % optim_cfg.val_every == 0 || step == optim_cfg.steps {
            let v = validate(&head)?;
            val_loss = Some(v);
            record.push(("val_loss", v as f64));
            ctx.line(
                &progress,
                format!("{stage} step {step}: loss {value:.4}, val {v:.4}"),
            );
        }
        ctx.metrics.log(stage, step, &record)?;
        if step < optim_cfg.steps && step % optim_cfg.checkpoint_every == 0 {
            let state = TrainerState {
                stage: stage.into(),
                step,
                done: false,
                rng: RngState::capture(&rng),
                val_loss,
                optim_sha256: None,
            };
            save_resume(&ctx.run, &saver, &head, &optim, &state, slot)?;
            slot = other_slot(slot);
            if ctx.interrupt_after == Some(step) {
                return Err(TrainError::Interrupted {
                    stage: stage.to_string(),
                    step,
                });
            }
        }
    }
    progress.finish_and_clear();
    let val = match val_loss {
        Some(v) => v,
        None => validate(&head)?,
    };
    let state = TrainerState {
        stage: stage.into(),
        step,
        done: true,
        rng: RngState::capture(&rng),
        val_loss: Some(val),
        optim_sha256: None,
    };
    save_output(&ctx.run, &gs.out, &saver, &head.valid(), &state)?;
    clear_resume(&ctx.run, stage);
    Ok(StageSummary {
        stage: stage.into(),
        steps: step,
        val_loss: val,
        stopped_early: false,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
