//! The "without staged training" ablation: the gaze head and the policy are trained jointly
//! from the start, with counterfactual supervision and the action objective in every step.
//!
//! One step on one batch:
//! 1. counterfactual relevance of the batch under the *current* policy (inference copy, no
//!    gradient), exactly as Stage II computes it ([`crate::stage2::relevance_batch`]);
//! 2. a gaze-head step on `L_gaze` of that relevance (the head reads the current policy's vision
//!    tokens and context);
//! 3. a policy step on `L_act + lambda_align * ||alpha - g_hat||^2`, with `g_hat` the head's map
//!    after step 2 (a constant for the policy) and PCGrad as in Stage III.
//!
//! The policy trains for `stage1.optim.steps + stage3.optim.steps` steps with Stage I's
//! optimizer settings, so it sees as many optimization steps as ActGaze's refined policy; the
//! head uses Stage II's learning rate and clip over the same number of steps. Outputs: the
//! policy `joint` and the head `joint-gaze`. Both resume from their own alternating slots
//! (`joint`, `joint-gaze`), written at the same steps.

use std::time::Instant;

use actgaze_gaze::GazeInput;
use actgaze_policy::FlowSample;
use burn::module::Module;
use burn::optim::GradientsParams;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::error::{Result, TrainError};
use crate::grads::clip_global_norm;
use crate::parallel::refine_grads;
use crate::policy_stage::{
    PolicyInit, StageSummary, check_finite, make_optimizer, policy_contents, validation_loss,
};
use crate::schedule::learning_rate;
use crate::stage2::{gaze_loss, head_config, intervention_spec, relevance_batch};
use crate::state::{
    GazeSaver, PolicySaver, RngState, Start, TrainerState, clear_resume, other_slot, save_output,
    save_resume, start_or_resume,
};

/// The metric and resume name of the joint policy, and its output checkpoint.
pub const JOINT: &str = "joint";
/// The resume name and output checkpoint of the jointly trained head.
pub const JOINT_GAZE: &str = "joint-gaze";

fn scalar(t: burn::tensor::Tensor<1>) -> f32 {
    t.try_into_vec_as::<f32>().expect("f32 scalar")[0]
}

/// Trains policy and gaze head jointly from scratch (see the module docs); saves `joint` and
/// `joint-gaze`.
///
/// # Errors
/// Data, model, checkpoint, resume and non-finite-loss errors.
pub fn train_joint(ctx: &mut TrainContext) -> Result<StageSummary> {
    let started = Instant::now();
    let total = ctx.cfg.stage1.optim.steps + ctx.cfg.stage3.optim.steps;
    let mut policy_optim_cfg = ctx.cfg.stage1.optim.clone();
    policy_optim_cfg.steps = total;
    let mut head_optim_cfg = ctx.cfg.stage2.optim.clone();
    head_optim_cfg.steps = total;
    let (lambda, use_pcgrad) = (ctx.cfg.stage3.lambda_align, ctx.cfg.stage3.pcgrad);
    let weight = ctx.cfg.gaze.camera_mass_weight;
    let spec = intervention_spec(ctx)?;
    let train_device = ctx.device.clone().autodiff();
    let net_config = ctx.policy_config();
    let policy_saver = PolicySaver(policy_contents(ctx, &net_config));
    let head_saver = GazeSaver;
    let seed = ctx.cfg.seed;
    let init = crate::pretrain::stage1_init(ctx)?;

    let Start {
        model: mut net,
        optim: mut net_optim,
        mut rng,
        step: start,
        mut slot,
        mut val_loss,
    } = start_or_resume(
        ctx,
        &policy_saver,
        JOINT,
        || make_optimizer(&policy_optim_cfg),
        &train_device,
        |ctx| {
            // Stage I's initialization, so the joint policy starts where ActGaze's does.
            let net = match &init {
                PolicyInit::Scratch => {
                    train_device.seed(seed.wrapping_add(1));
                    net_config.init(&train_device)?
                }
                PolicyInit::From(name) => ctx.load_policy(name, &train_device)?,
            };
            Ok((net, ChaCha8Rng::seed_from_u64(seed.wrapping_add(4))))
        },
    )?;
    net = crate::policy_stage::frozen_vision(ctx, net);
    let Start {
        model: mut head,
        optim: mut head_optim,
        step: head_start,
        ..
    } = start_or_resume(
        ctx,
        &head_saver,
        JOINT_GAZE,
        || make_optimizer(&head_optim_cfg),
        &train_device,
        |ctx| {
            train_device.seed(seed.wrapping_add(20));
            Ok((
                head_config(ctx).init(&train_device)?,
                ChaCha8Rng::seed_from_u64(seed.wrapping_add(21)),
            ))
        },
    )?;
    if head_start != start {
        return Err(TrainError::Resume {
            path: ctx.run.root().to_path_buf(),
            reason: format!(
                "the joint policy resumes at step {start} but its gaze head at step \
                 {head_start}; delete the `{JOINT}` and `{JOINT_GAZE}` resume slots to restart"
            ),
        });
    }

    let progress = ctx.progress(JOINT, total as u64, start as u64);
    let mut step = start;
    while step < total {
        let frames = ctx.data.sample_train(policy_optim_cfg.batch_size, &mut rng);
        // 1-2: relevance under the current policy, then one head step.
        let current = net.valid();
        let rb = relevance_batch(ctx, &current, &spec, &frames, &mut rng)?;
        let out = gaze_loss(&head, &spec, &rb, weight)?;
        let gaze_value = scalar(out.loss.clone());
        check_finite("gaze loss", gaze_value, JOINT, step, ctx, &frames)?;
        let grads = GradientsParams::from_grads(out.loss.backward(), &head);
        let (grads, head_norm) = clip_global_norm(&head, grads, head_optim_cfg.grad_clip);
        let head_lr = learning_rate(step, &head_optim_cfg);
        head = head_optim.step(head_lr, head, grads);
        // 3: one policy step towards the updated head's map.
        let g_hat = head
            .valid()
            .forward(GazeInput::new(
                rb.relevance.clean_tokens.clone(),
                rb.context.clone(),
            ))?
            .g_hat
            .to_device(&train_device)
            .detach();
        let batch = ctx.data.batch(&frames, &train_device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut rng)?;
        let s = refine_grads(
            &net,
            &batch.obs,
            &flow,
            g_hat,
            lambda,
            use_pcgrad,
            policy_optim_cfg.shards,
        )?;
        check_finite("action loss", s.act, JOINT, step, ctx, &frames)?;
        check_finite("alignment loss", s.align, JOINT, step, ctx, &frames)?;
        let (grads, grad_norm) = clip_global_norm(&net, s.grads, policy_optim_cfg.grad_clip);
        let lr = learning_rate(step, &policy_optim_cfg);
        net = net_optim.step(lr, net, grads);
        step += 1;
        progress.set_position(step as u64);
        progress.set_message(format!("loss {:.4}, gaze {gaze_value:.4}", s.act));

        let mut record = vec![
            ("loss", s.act as f64),
            ("align_loss", s.align as f64),
            ("gaze_loss", gaze_value as f64),
            ("lr", lr),
            ("grad_norm", grad_norm),
            ("gaze_grad_norm", head_norm),
        ];
        if let Some(c) = s.cosine {
            record.push(("grad_cosine", c));
        }
        if step % policy_optim_cfg.val_every == 0 || step == total {
            let v = validation_loss(ctx, &net.valid())?;
            val_loss = Some(v);
            record.push(("val_loss", v as f64));
            ctx.line(
                &progress,
                format!(
                    "{JOINT} step {step}: loss {:.4}, gaze {gaze_value:.4}, val {v:.4}",
                    s.act
                ),
            );
        }
        ctx.metrics.log(JOINT, step, &record)?;
        if step < total && step % policy_optim_cfg.checkpoint_every == 0 {
            let state = |stage: &str| TrainerState {
                stage: stage.into(),
                step,
                done: false,
                rng: RngState::capture(&rng),
                val_loss,
                optim_sha256: None,
            };
            save_resume(
                &ctx.run,
                &head_saver,
                &head,
                &head_optim,
                &state(JOINT_GAZE),
                slot,
            )?;
            save_resume(
                &ctx.run,
                &policy_saver,
                &net,
                &net_optim,
                &state(JOINT),
                slot,
            )?;
            slot = other_slot(slot);
            if ctx.interrupt_after == Some(step) {
                return Err(TrainError::Interrupted {
                    stage: JOINT.into(),
                    step,
                });
            }
        }
    }
    progress.finish_and_clear();
    let val = match val_loss {
        Some(v) => v,
        None => validation_loss(ctx, &net.valid())?,
    };
    let state = |stage: &str| TrainerState {
        stage: stage.into(),
        step,
        done: true,
        rng: RngState::capture(&rng),
        val_loss: Some(val),
        optim_sha256: None,
    };
    save_output(
        &ctx.run,
        JOINT_GAZE,
        &head_saver,
        &head.valid(),
        &state(JOINT_GAZE),
    )?;
    save_output(&ctx.run, JOINT, &policy_saver, &net.valid(), &state(JOINT))?;
    clear_resume(&ctx.run, JOINT_GAZE);
    clear_resume(&ctx.run, JOINT);
    Ok(StageSummary {
        stage: JOINT.into(),
        steps: step,
        val_loss: val,
        stopped_early: false,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
