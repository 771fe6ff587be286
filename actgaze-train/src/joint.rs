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
//! The policy trains for the steps the staged policy took: the steps Stage I actually took (its
//! `eps_act` rule may stop it before `stage1.optim.steps`) plus `stage3.optim.steps`, with Stage
//! I's optimizer settings, so it sees as many optimization steps as ActGaze's refined policy
//! (the paper's same-steps protocol), never more; the head uses Stage II's learning rate and
//! clip over the same number of steps.
//!
//! Where Stage I's count comes from: [`crate::recipe::ensure`] reads it from the `stage1`
//! checkpoint of the joint run's own directory (its trainer state,
//! [`crate::stage_loop::summary_of`]) and trains Stage I there first when the directory has
//! none. The reproduction copies the main run's `stage1` (and `pretrained`) checkpoint into the
//! joint experiment's directory before it starts, so the budget is the main run's Stage I, read
//! from the checkpoint that was trained, not recomputed; the same config and seed would train
//! the same Stage I anyway, the copy only saves the time. Reading it from the checkpoint, not a
//! command-line number, keeps the count right on resume: an interrupted joint run resumes with
//! the same budget because the `stage1` checkpoint it was derived from is still there. Outputs: the
//! policy `joint` and the head `joint-gaze`. Both resume from their own alternating slots
//! (`joint`, `joint-gaze`), written at the same steps.

use actgaze_core::Stage;
use actgaze_core::config::OptimConfig;
use actgaze_gaze::{GazeHead, GazeInput};
use actgaze_policy::{FlowSample, PolicyNet};
use burn::module::Module;
use burn::optim::GradientsParams;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::error::{Result, TrainError};
use crate::metrics::MetricLine;
use crate::parallel::ScalarF32;
use crate::policy_stage::{PolicyInit, start_policy, validation_loss};
use crate::relevance::InterventionSpec;
use crate::stage_loop::{Begin, Method, StepAt, StepOutput, Trainee, Validated};
use crate::stage2::{gaze_loss, intervention_spec, relevance_batch, start_head};
use crate::stage3::refine_grads;
use crate::state::{GazeSaver, PolicySaver, TrainerState};

pub use actgaze_core::stage::{JOINT, JOINT_GAZE};

/// The jointly trained policy and head.
pub struct JointModels {
    /// The policy.
    pub policy: Trainee<PolicyNet>,
    /// The gaze head.
    pub head: Trainee<GazeHead>,
}

/// The joint ablation as a [`Method`] (see the module docs).
pub struct JointMethod {
    policy_optim: OptimConfig,
    head_optim: OptimConfig,
    init: PolicyInit,
    spec: InterventionSpec,
    lambda: f32,
    pcgrad: bool,
    camera_mass_weight: f32,
    saver: PolicySaver,
}

impl JointMethod {
    /// The ablation of `ctx`'s run, starting where Stage I starts (`init`: scratch or the
    /// pretrained network), for `stage1_steps` (the steps the staged run's Stage I took) plus
    /// `stage3.optim.steps` steps.
    ///
    /// # Errors
    /// An invalid candidate set.
    pub fn new(ctx: &TrainContext, init: PolicyInit, stage1_steps: usize) -> Result<Self> {
        let total = Self::budget(ctx, stage1_steps);
        let mut policy_optim = ctx.cfg.stage1.optim.clone();
        policy_optim.steps = total;
        let mut head_optim = ctx.cfg.stage2.optim.clone();
        head_optim.steps = total;
        Ok(JointMethod {
            policy_optim,
            head_optim,
            init,
            spec: intervention_spec(ctx)?,
            lambda: ctx
                .cfg
                .stage3
                .align_weight(ctx.cfg.task, crate::VIEWS * actgaze_core::PATCHES_PER_VIEW),
            pcgrad: ctx.cfg.stage3.pcgrad,
            camera_mass_weight: ctx.cfg.gaze.camera_mass_weight,
            saver: PolicySaver::new(ctx, &ctx.policy_config()),
        })
    }
}

impl JointMethod {
    /// The joint run's steps: `stage1_steps + stage3.optim.steps`.
    pub fn budget(ctx: &TrainContext, stage1_steps: usize) -> usize {
        stage1_steps + ctx.cfg.stage3.optim.steps
    }
}

impl Method for JointMethod {
    type Models = JointModels;

    fn stage(&self) -> Stage {
        Stage::Joint
    }

    fn optim(&self) -> &OptimConfig {
        &self.policy_optim
    }

    fn start(&mut self, ctx: &mut TrainContext) -> Result<Begin<Self::Models>> {
        // Stage I's initialization (`Stage::Joint`'s salts), so the joint policy starts where
        // ActGaze's does.
        let begin = start_policy(
            ctx,
            &self.saver,
            Stage::Joint,
            &self.policy_optim,
            &self.init,
        )?;
        let head = start_head(ctx, JOINT_GAZE, &self.head_optim)?;
        if head.step != begin.step {
            return Err(TrainError::Resume {
                path: ctx.run.root().to_path_buf(),
                reason: format!(
                    "the joint policy resumes at step {} but its gaze head at step {}; delete \
                     the `{JOINT}` and `{JOINT_GAZE}` resume slots to restart",
                    begin.step, head.step
                ),
            });
        }
        Ok(Begin {
            models: JointModels {
                policy: begin.models,
                head: head.models,
            },
            rng: begin.rng,
            step: begin.step,
            slot: begin.slot,
            val_loss: begin.val_loss,
        })
    }

    fn step(
        &mut self,
        at: &StepAt<'_>,
        m: Self::Models,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Self::Models, StepOutput)> {
        let ctx = at.ctx;
        let train_device = ctx.device.clone().autodiff();
        let JointModels { policy, head } = m;
        // 1-2: relevance under the current policy, then one head step.
        let current = policy.model.valid();
        // The joint ablation keeps no token cache: it encodes the clean views at every step.
        let rb = relevance_batch(ctx, &current, &self.spec, at.frames, None, rng)?;
        let out = gaze_loss(&head.model, &self.spec, &rb, self.camera_mass_weight)?;
        let gaze_value = ScalarF32::into_scalar_f32(out.loss.clone());
        at.finite("gaze loss", gaze_value)?;
        let grads = GradientsParams::from_grads(out.loss.backward(), &head.model);
        let (head, head_update) = head.update(grads, at.step, &self.head_optim);
        // 3: one policy step towards the updated head's map.
        let g_hat = head
            .model
            .valid()
            .forward(GazeInput::new(
                rb.relevance.clean_tokens.clone(),
                rb.context.clone(),
            ))?
            .g_hat
            .to_device(&train_device)
            .detach();
        let batch = ctx.data.batch(at.frames, &train_device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, rng)?;
        let s = refine_grads(
            &policy.model,
            &batch.obs,
            &flow,
            g_hat,
            self.lambda,
            self.pcgrad,
            self.policy_optim.shards,
        )?;
        at.finite("action loss", s.act)?;
        at.finite("alignment loss", s.align)?;
        let (policy, u) = policy.update(s.grads, at.step, &self.policy_optim);
        let line = MetricLine {
            align_loss: Some(f64::from(s.align)),
            grad_cosine: s.cosine,
            gaze_loss: Some(f64::from(gaze_value)),
            gaze_grad_norm: Some(head_update.grad_norm),
            ..u.line()
        };
        Ok((
            JointModels { policy, head },
            StepOutput {
                loss: s.act,
                line,
                message: format!("loss {:.4}, gaze {gaze_value:.4}", s.act),
            },
        ))
    }

    fn validate(&self, ctx: &TrainContext, m: &Self::Models) -> Result<Validated> {
        Ok(validation_loss(ctx, &m.policy.model.valid())?.into())
    }

    fn save_resume(
        &self,
        ctx: &TrainContext,
        m: &Self::Models,
        state: &TrainerState,
        slot: char,
    ) -> Result<()> {
        m.head
            .save_resume(ctx, &GazeSaver, &head_state(state), slot)?;
        m.policy.save_resume(ctx, &self.saver, state, slot)
    }

    fn save_output(
        &self,
        ctx: &TrainContext,
        m: &Self::Models,
        state: &TrainerState,
    ) -> Result<()> {
        m.head
            .save_output(ctx, JOINT_GAZE, &GazeSaver, &head_state(state))?;
        m.policy.save_output(ctx, JOINT, &self.saver, state)
    }
}

/// The head's trainer state beside the policy's: the same step and generator, its own slots.
fn head_state(state: &TrainerState) -> TrainerState {
    TrainerState {
        stage: JOINT_GAZE.into(),
        ..state.clone()
    }
}
