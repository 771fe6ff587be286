//! The policy stages' step, on the one [`crate::stage_loop`]:
//!
//! - **Stage I** (`stage1`): policy initialization from scratch with `L_act`, stopped by the
//!   validation action loss `eps_act` or the step cap.
//! - **Base continuation** (`base`): Stage I's policy trained further with `L_act` alone, with
//!   Stage III's optimizer settings and step count, so base and ActGaze see the same number of
//!   optimization steps (the paper's fair-comparison protocol).
//! - **Stage III** (`stage3`, gaze-to-action refinement, eq. 4 of the paper): the policy
//!   re-initialized from Stage I, trained on the objective of [`crate::stage3`] (its guidance
//!   [`Alignment`] and its gradient [`refine_grads`]).
//!
//! One step: draw `(t, noise)` for the loop's frames, losses, backward, global-norm clip, AdamW
//! with warm-up + cosine learning rate. A non-finite loss stops the run with the step and the
//! batch's frames named.

use std::sync::Mutex;

use actgaze_core::Stage;
use actgaze_core::config::OptimConfig;
use actgaze_core::sgt::{MIN_PATCH_COVERAGE, boxes_to_patch_mask, frame_alignment};
use actgaze_policy::{
    CheckpointContents, FlowSample, Observation, PolicyNet, PolicyNetConfig, TokenObservation,
};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::error::Result;
use crate::metrics::MetricLine;
use crate::parallel::StepInput;
use crate::stage_loop::{Begin, Method, StepAt, StepOutput, Trainee, Validated, make_optimizer};
use crate::stage3::{Alignment, refine_grads};
use crate::state::{PolicySaver, TrainerState, start_or_resume};
use crate::token_cache::{SharedTokenCache, TokenCache, lock};

/// Validation frames per pass (spread evenly over the validation episodes).
pub const VAL_FRAMES: usize = 128;

/// Where a policy stage starts.
#[derive(Debug, Clone)]
pub enum PolicyInit {
    /// Fresh weights from the config's seed and the stage's salt.
    Scratch,
    /// The weights of a saved stage output (e.g. `stage1`).
    From(String),
}

/// The mean validation action loss of `net` over the fixed validation frames, under a fixed
/// `(t, noise)` draw so that values are comparable across steps and runs.
///
/// # Errors
/// Batch or loss errors.
pub fn validation_loss(ctx: &TrainContext, net: &PolicyNet) -> Result<f32> {
    cached_validation_loss(ctx, net, None)
}

/// [`validation_loss`] with the vision tokens of a frozen ViT taken from (and added to)
/// `cache`; `net` is on the inference device.
///
/// # Errors
/// Batch or loss errors.
pub fn cached_validation_loss(
    ctx: &TrainContext,
    net: &PolicyNet,
    cache: Option<&Mutex<TokenCache>>,
) -> Result<f32> {
    Ok(validation(ctx, net, cache)?.loss)
}

/// The validation pass of the policy stages on the [`VAL_FRAMES`] held-out frames: the mean
/// action loss, and with ground truth (the simulator's demonstrations) `val_sgt`, the S_GT of
/// the attention `alpha` of the same loss pass (at the drawn flow time, not averaged over the
/// denoising steps as the report's is) over the frames with something relevant in view: how
/// far Stage III moved the attention, on held-out demonstrations, at every validation.
///
/// # Errors
/// Batch or loss errors.
pub fn validation(
    ctx: &TrainContext,
    net: &PolicyNet,
    cache: Option<&Mutex<TokenCache>>,
) -> Result<Validated> {
    let frames = ctx.data.val_subset(VAL_FRAMES);
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.cfg.seed ^ 0x5EED_0000_0000_0001);
    let side = ctx.data.dataset.image_side();
    let grid = actgaze_core::PatchGrid::new(side)?;
    let mut total = 0.0f64;
    let (mut sgt, mut seen) = (0.0f64, 0usize);
    for chunk in frames.chunks(32) {
        let batch = ctx.data.batch(chunk, &ctx.device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut rng)?;
        let loss = match cache {
            None => net.loss(&batch.obs, &flow)?,
            Some(cache) => {
                let tokens = lock(cache).tokens(
                    &ctx.data,
                    || net.clone(),
                    &ctx.device,
                    chunk,
                    &ctx.device,
                )?;
                with_tokens(&batch.obs, tokens).loss(net, &flow)?
            }
        };
        let values = loss
            .per_sample
            .try_into_vec_as::<f32>()
            .expect("f32 losses");
        total += values.iter().map(|&v| v as f64).sum::<f64>();
        let [_, p] = loss.alpha.dims();
        let alpha = loss.alpha.try_into_vec_as::<f32>().expect("f32 maps");
        for (f, map) in chunk.iter().zip(alpha.chunks(p)) {
            let Some(boxes) = ctx.data.dataset.episodes[f.episode].gt_boxes.get(f.t) else {
                continue;
            };
            let mask: Vec<bool> = boxes
                .iter()
                .flat_map(|b| boxes_to_patch_mask(b, grid, MIN_PATCH_COVERAGE))
                .collect();
            if mask.iter().any(|&m| m) {
                sgt += f64::from(frame_alignment(map, &mask)?);
                seen += 1;
            }
        }
    }
    Ok(Validated {
        loss: (total / frames.len().max(1) as f64) as f32,
        keypoint_loss: None,
        sgt: (seen > 0).then(|| sgt / seen as f64),
    })
}

/// `obs` with its images replaced by their vision tokens.
fn with_tokens(obs: &Observation, vision_tokens: Tensor<3>) -> TokenObservation {
    TokenObservation {
        vision_tokens,
        state: obs.state.clone(),
        language: obs.language.clone(),
    }
}

/// Stage III's `lambda * L_align` and the cosine of its gradient with `L_act`'s (PCGrad only).
type AlignTerms = (f32, Option<f64>);

/// One policy step's gradient and `L_act` from `input` (images or cached tokens): the action
/// loss alone, or with `align` (the guidance and its `g_hat`) Stage III's refinement, whose
/// alignment loss and gradient cosine come back as well.
fn policy_grads(
    net: &PolicyNet,
    input: &impl StepInput,
    flow: &FlowSample,
    align: Option<(&Alignment, Tensor<2>)>,
    shards: usize,
) -> Result<(GradientsParams, f32, Option<AlignTerms>)> {
    Ok(match align {
        None => {
            let (grads, value) = crate::parallel::action_grads(net, input, flow, shards)?;
            (grads, value, None)
        }
        Some((a, g_hat)) => {
            let s = refine_grads(net, input, flow, g_hat, a.lambda, a.pcgrad, shards)?;
            (s.grads, s.act, Some((s.align, s.cosine)))
        }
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

/// `net` with its ViT fixed when `stage1.freeze_vision` is on: no gradient reaches the ViT, so
/// the optimizer never moves it (and autodiff does not track its forward pass).
pub(crate) fn frozen_vision(ctx: &TrainContext, mut net: PolicyNet) -> PolicyNet {
    if ctx.cfg.stage1.freeze_vision {
        net.prefix.vit = net.prefix.vit.no_grad();
    }
    net
}

/// A policy and its optimizer at the start of `stage`: from its newest resume slot when the run
/// resumes, else `init` (fresh weights from the stage's salt, or a saved checkpoint), with the
/// ViT frozen when `stage1.freeze_vision` is on.
///
/// # Errors
/// Resume-slot and checkpoint errors.
pub(crate) fn start_policy(
    ctx: &mut TrainContext,
    saver: &PolicySaver,
    stage: Stage,
    optim: &OptimConfig,
    init: &PolicyInit,
) -> Result<Begin<Trainee<PolicyNet>>> {
    let train_device = ctx.device.clone().autodiff();
    let net_config = ctx.policy_config();
    let (init_salt, rng_salt) = stage.salts();
    let seed = ctx.cfg.seed;
    let start = start_or_resume(
        ctx,
        saver,
        &stage.name(),
        || make_optimizer(optim),
        &train_device,
        |ctx| {
            let net = match init {
                PolicyInit::Scratch => actgaze_vision::init_seeded(
                    &train_device,
                    seed.wrapping_add(init_salt),
                    |host| {
                        Ok::<_, crate::error::TrainError>(
                            net_config.init(host)?.with_kernels(ctx.cfg.kernels),
                        )
                    },
                )?,
                PolicyInit::From(name) => ctx.load_policy(name, &train_device)?,
            };
            Ok((net, ChaCha8Rng::seed_from_u64(seed.wrapping_add(rng_salt))))
        },
    )?;
    let mut begin = Begin::from(start);
    begin.models.model = frozen_vision(ctx, begin.models.model);
    Ok(begin)
}

/// A policy stage as a [`Method`]: Stage I (`eps_act` stopping, no alignment), the base
/// continuation (no alignment) or Stage III (with `align`).
pub struct PolicyMethod<'a> {
    stage: Stage,
    optim: OptimConfig,
    init: PolicyInit,
    eps_act: Option<f32>,
    align: Option<&'a Alignment>,
    saver: PolicySaver,
    /// The frozen ViT's tokens per frame (`stage1.freeze_vision` with a cache budget), the
    /// run's shared cache, taken when the stage starts.
    cache: Option<SharedTokenCache>,
    /// Whether Stage III's frozen policy has the cache's ViT, so that `g_hat` reads the cached
    /// tokens too.
    align_cached: bool,
}

impl<'a> PolicyMethod<'a> {
    /// Stage I of `ctx`'s config, from `init` (scratch or the pretrained network).
    pub fn stage1(ctx: &TrainContext, init: PolicyInit) -> Self {
        Self::new(
            ctx,
            Stage::Stage1,
            ctx.cfg.stage1.optim.clone(),
            init,
            Some(ctx.cfg.stage1.eps_act),
            None,
        )
    }

    /// The base continuation: Stage I's policy with Stage III's optimizer settings and steps.
    pub fn base(ctx: &TrainContext) -> Self {
        Self::new(
            ctx,
            Stage::Base,
            ctx.cfg.stage3.optim.clone(),
            PolicyInit::From(Stage::Base.source()),
            None,
            None,
        )
    }

    /// Stage III of `stage`'s round (a [`Stage::Refine`]): from [`Stage::source`], aligned with
    /// `align`, with Stage III's optimizer settings.
    pub fn refine(ctx: &TrainContext, stage: Stage, align: &'a Alignment) -> Self {
        Self::new(
            ctx,
            stage,
            ctx.cfg.stage3.optim.clone(),
            PolicyInit::From(stage.source()),
            None,
            Some(align),
        )
    }

    /// Any policy stage: `stage` names it and salts its seeds; `eps_act` stops it early;
    /// `align` adds Stage III's alignment term.
    pub fn new(
        ctx: &TrainContext,
        stage: Stage,
        optim: OptimConfig,
        init: PolicyInit,
        eps_act: Option<f32>,
        align: Option<&'a Alignment>,
    ) -> Self {
        PolicyMethod {
            stage,
            optim,
            init,
            eps_act,
            align,
            saver: PolicySaver::new(ctx, &ctx.policy_config()),
            cache: None,
            align_cached: false,
        }
    }
}

impl PolicyMethod<'_> {
    /// Frames whose frozen-ViT tokens the stage has cached, `None` when it runs without a
    /// cache ([`TokenCache::shared`]).
    pub fn cached_frames(&self) -> Option<usize> {
        self.cache.as_ref().map(|c| lock(c).len())
    }
}

impl Method for PolicyMethod<'_> {
    type Models = Trainee<PolicyNet>;

    fn stage(&self) -> Stage {
        self.stage
    }

    fn optim(&self) -> &OptimConfig {
        &self.optim
    }

    fn start(&mut self, ctx: &mut TrainContext) -> Result<Begin<Self::Models>> {
        let begin = start_policy(ctx, &self.saver, self.stage, &self.optim, &self.init)?;
        let verbose = ctx.verbose;
        self.cache = TokenCache::shared(ctx, &begin.models.model, verbose);
        self.align_cached = match (&self.cache, self.align) {
            (Some(cache), Some(align)) => lock(cache).made_by(&align.frozen),
            _ => false,
        };
        Ok(begin)
    }

    fn step(
        &mut self,
        at: &StepAt<'_>,
        t: Self::Models,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Self::Models, StepOutput)> {
        let train_device = at.ctx.device.clone().autodiff();
        let shards = self.optim.shards;
        let batch = at.ctx.data.batch(at.frames, &train_device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &at.ctx.cfg.policy, rng)?;
        let tokens = match &self.cache {
            None => None,
            Some(cache) => Some(with_tokens(
                &batch.obs,
                lock(cache).tokens(
                    &at.ctx.data,
                    || t.model.valid(),
                    &at.ctx.device,
                    at.frames,
                    &train_device,
                )?,
            )),
        };
        let align = match self.align {
            Some(a) => {
                // The frozen policy's ViT is the trainee's: the step's cached tokens serve both.
                let frozen_tokens = match &tokens {
                    Some(o) if self.align_cached => {
                        Some(o.vision_tokens.clone().without_autodiff())
                    }
                    _ => None,
                };
                Some((a, a.g_hat(&batch.obs, frozen_tokens, &train_device)?))
            }
            None => None,
        };
        let (grads, value, aligned) = match &tokens {
            None => policy_grads(&t.model, &batch.obs, &flow, align, shards)?,
            Some(o) => policy_grads(&t.model, o, &flow, align, shards)?,
        };
        at.finite("action loss", value)?;
        let (mut align_loss, mut grad_cosine) = (None, None);
        if let Some((align, cosine)) = aligned {
            at.finite("alignment loss", align)?;
            align_loss = Some(f64::from(align));
            grad_cosine = cosine;
        }
        let (t, u) = t.update(grads, at.step, &self.optim);
        Ok((
            t,
            StepOutput {
                loss: value,
                line: MetricLine {
                    align_loss,
                    grad_cosine,
                    ..u.line()
                },
                message: format!("loss {value:.4}"),
            },
        ))
    }

    fn validate(&self, ctx: &TrainContext, t: &Self::Models) -> Result<Validated> {
        validation(ctx, &t.model.valid(), self.cache.as_deref())
    }

    fn stop(&self, val_loss: f32) -> bool {
        self.eps_act.is_some_and(|eps| val_loss < eps)
    }

    fn save_resume(
        &self,
        ctx: &TrainContext,
        t: &Self::Models,
        state: &TrainerState,
        slot: char,
    ) -> Result<()> {
        t.save_resume(ctx, &self.saver, state, slot)
    }

    fn save_output(
        &self,
        ctx: &TrainContext,
        t: &Self::Models,
        state: &TrainerState,
    ) -> Result<()> {
        t.save_output(ctx, &self.stage.output(), &self.saver, state)
    }
}
