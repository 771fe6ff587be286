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

fn scalar(t: burn::tensor::Tensor<1>) -> f32 {
    t.try_into_vec_as::<f32>().expect("f32 scalar")[0]
}

/// Runs Stage II: trains the gaze head on the frozen Stage I policy and saves `gaze`.
///
/// # Errors
/// Data, policy, gaze, checkpoint and non-finite-loss errors.
pub fn train_gaze(ctx: &mut TrainContext) -> Result<StageSummary> {
    const STAGE: &str = "stage2";
    let started = Instant::now();
    let optim_cfg = ctx.cfg.stage2.optim.clone();
    let train_device = ctx.device.clone().autodiff();
    let policy = ctx.load_policy("stage1", &ctx.device)?;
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
        STAGE,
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
    let val_batch = relevance_batch(ctx, &policy, &spec, &val_frames, &mut val_rng)?;

    let progress = ctx.progress(STAGE, optim_cfg.steps as u64, start as u64);
    let mut step = start;
    let mut val_loss = None;
    while step < optim_cfg.steps {
        let frames = ctx.data.sample_train(optim_cfg.batch_size, &mut rng);
        let batch = relevance_batch(ctx, &policy, &spec, &frames, &mut rng)?;
        let out = gaze_loss(&head, &spec, &batch, weight)?;
        let value = scalar(out.loss.clone());
        if !value.is_finite() {
            return Err(TrainError::NonFinite {
                what: "gaze loss",
                value,
                stage: STAGE,
                step,
                frames: ctx.data.describe(&frames),
            });
        }
        let grads = GradientsParams::from_grads(out.loss.backward(), &head);
        let (grads, grad_norm) = clip_global_norm(&head, grads, optim_cfg.grad_clip);
        let lr = learning_rate(step, &optim_cfg);
        head = optim.step(lr, head, grads);
        step += 1;
        progress.set_position(step as u64);
        progress.set_message(format!("gaze loss {value:.4}"));
        let clean: f32 = batch.relevance.clean_loss.iter().sum::<f32>()
            / batch.relevance.clean_loss.len() as f32;
        let mut record = vec![
            ("loss", value as f64),
            ("candidate_term", scalar(out.candidate_term) as f64),
            ("camera_term", scalar(out.camera_term) as f64),
            ("clean_action_loss", clean as f64),
            ("lr", lr),
            ("grad_norm", grad_norm),
        ];
        if step % optim_cfg.val_every == 0 || step == optim_cfg.steps {
            let v = scalar(gaze_loss(&head.valid(), &spec, &val_batch, weight)?.loss);
            val_loss = Some(v);
            record.push(("val_loss", v as f64));
            ctx.line(
                &progress,
                format!("{STAGE} step {step}: gaze loss {value:.4}, val {v:.4}"),
            );
        }
        ctx.metrics.log(STAGE, step, &record)?;
        if step < optim_cfg.steps && step % optim_cfg.checkpoint_every == 0 {
            let state = TrainerState {
                stage: STAGE.into(),
                step,
                done: false,
                rng: RngState::capture(&rng),
                val_loss,
                optim_sha256: None,
            };
            save_resume(&ctx.run, &saver, &head, &optim, &state, slot)?;
            slot = other_slot(slot);
            if ctx.interrupt_after == Some(step) {
                return Err(TrainError::Interrupted { stage: STAGE, step });
            }
        }
    }
    progress.finish_and_clear();
    let val = match val_loss {
        Some(v) => v,
        None => scalar(gaze_loss(&head.valid(), &spec, &val_batch, weight)?.loss),
    };
    let state = TrainerState {
        stage: STAGE.into(),
        step,
        done: true,
        rng: RngState::capture(&rng),
        val_loss: Some(val),
        optim_sha256: None,
    };
    save_output(&ctx.run, "gaze", &saver, &head.valid(), &state)?;
    clear_resume(&ctx.run, STAGE);
    Ok(StageSummary {
        stage: STAGE.into(),
        steps: step,
        val_loss: val,
        stopped_early: false,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
