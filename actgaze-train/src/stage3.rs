//! Stage III, gaze-to-action refinement (eq. 4 of the paper):
//!
//! `L_refine = L_act + lambda_align * ||alpha - g_hat||^2`
//!
//! - `g_hat` `[batch, views * 256]` is the frozen gaze head's map on the frozen Stage I
//!   policy's vision tokens and context ([`Alignment::g_hat`]), a constant of the step;
//! - `alpha` is the refined policy's action-to-vision attention of the same `L_act` pass
//!   ([`actgaze_policy::LossOutput::alpha`]), both normalized over all valid patches;
//! - the squared distance is [`actgaze_gaze::alignment_loss`], weighted by `lambda_align`
//!   (per task, scaled by `[stage3] alignment`: [`actgaze_core::config::Stage3Config::align_weight`]);
//! - with PCGrad on, the two terms' gradients come from two forward/backward passes (burn has no
//!   `retain_graph`) and are combined by [`crate::pcgrad::pcgrad`] (the paper's conflict-free
//!   update): where they conflict, `L_align`'s gradient is projected off `L_act`'s.
//!
//! [`refine_grads`] is the whole objective of one step; the stage itself runs on the policy
//! stages' loop ([`crate::policy_stage::PolicyMethod::refine`]), beside the base continuation
//! with the same budget.

use actgaze_gaze::{GazeHead, GazeInput, alignment_loss};
use actgaze_policy::{FlowSample, LanguageTokens, Observation, PolicyNet, TokenObservation};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};

use crate::context::TrainContext;
use crate::error::Result;
use crate::parallel::{ScalarF32, StepInput, bounds, own_leaves, run_parts, slice_flow, sum};
use crate::pcgrad::pcgrad;

/// The gaze guidance of Stage III.
pub struct Alignment {
    /// The frozen gaze head (inference device).
    pub head: GazeHead,
    /// The frozen Stage I policy whose vision tokens and context the head reads (inference).
    pub frozen: PolicyNet,
    /// The weight on `||alpha - g_hat||^2`: `lambda_align`, scaled by `[stage3] alignment`
    /// ([`actgaze_core::config::Stage3Config::align_weight`]).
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
            lambda: ctx
                .cfg
                .stage3
                .align_weight(ctx.cfg.task, crate::VIEWS * actgaze_core::PATCHES_PER_VIEW),
            pcgrad: ctx.cfg.stage3.pcgrad,
        })
    }

    /// `g_hat` `[B, V * 256]` of a training batch, computed on the inference device and returned
    /// as a constant on `device`. `tokens` are the frozen policy's vision tokens of `obs` on the
    /// inference device when the caller has them (a run's token cache); `None` encodes the
    /// images.
    ///
    /// # Errors
    /// Policy and gaze errors.
    pub fn g_hat(
        &self,
        obs: &Observation,
        tokens: Option<Tensor<3>>,
        device: &Device,
    ) -> Result<Tensor<2>> {
        let tokens = match tokens {
            Some(t) => t,
            None => self
                .frozen
                .encode_vision(obs.images.clone().without_autodiff())?,
        };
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

/// One Stage III gradient and its loss values.
pub struct AlignStep {
    /// The combined gradient.
    pub grads: GradientsParams,
    /// `L_act` of the batch.
    pub act: f32,
    /// `lambda * L_align` of the batch.
    pub align: f32,
    /// Cosine of the two terms' gradients (PCGrad only).
    pub cosine: Option<f64>,
}

/// One Stage III gradient, `L_act + lambda * L_align` over `shards` micro-batches: by the
/// backward of the plain sum, or with PCGrad from the two terms' batch gradients, each summed
/// over the micro-batches first and then combined by [`pcgrad`] (so the projection sees the
/// same batch gradients as without micro-batches). PCGrad takes two forward/backward passes
/// per micro-batch: burn cannot backward one graph twice.
///
/// # Shapes
/// - `g_hat`: `[batch, views * 256]`, a constant
///
/// # Errors
/// Policy and gaze shape errors.
pub fn refine_grads(
    net: &PolicyNet,
    obs: &impl StepInput,
    flow: &FlowSample,
    g_hat: Tensor<2>,
    lambda: f32,
    use_pcgrad: bool,
    shards: usize,
) -> Result<AlignStep> {
    let batch = flow.batch_size();
    let parts = bounds(batch, shards);
    // Per shard: (gradient of L_act or of the plain sum, gradient of L_align with PCGrad, values).
    let per_shard = run_parts(&parts, |start, len| {
        let local = own_leaves(net);
        let net = &local;
        let (o, f, g) = if parts.len() == 1 {
            (obs.clone(), flow.clone(), g_hat.clone())
        } else {
            (
                obs.part(start, len),
                slice_flow(flow, start, len),
                g_hat.clone().narrow(0, start, len),
            )
        };
        let scale = len as f32 / batch as f32;
        let terms = || -> Result<(Tensor<1>, Tensor<1>)> {
            let out = o.loss(net, &f)?;
            let l_act = out.per_sample.mean().mul_scalar(scale);
            let l_align = alignment_loss(out.alpha, g.clone())?
                .mean()
                .mul_scalar(lambda * scale);
            Ok((l_act, l_align))
        };
        let (l_act, l_align) = terms()?;
        let values = (
            l_act.clone().into_scalar_f32(),
            l_align.clone().into_scalar_f32(),
        );
        if !use_pcgrad {
            let g_sum = GradientsParams::from_grads((l_act + l_align).backward(), net);
            return Ok((g_sum, None, values));
        }
        let g_act = GradientsParams::from_grads(l_act.backward(), net);
        drop(l_align);
        let (_, l_align) = terms()?;
        let g_align = GradientsParams::from_grads(l_align.backward(), net);
        Ok((g_act, Some(g_align), values))
    })?;
    let (mut g_first, mut g_align) = (None, None);
    let (mut act, mut align) = (0.0f32, 0.0f32);
    for (first, second, (a, l)) in per_shard {
        act += a;
        align += l;
        g_first = sum(net, g_first, first);
        if let Some(second) = second {
            g_align = sum(net, g_align, second);
        }
    }
    let first = g_first.unwrap_or_default();
    let (grads, cosine) = if use_pcgrad {
        let (grads, stats) = pcgrad(net, first, g_align.unwrap_or_default());
        (grads, Some(stats.cosine()))
    } else {
        (first, None)
    };
    Ok(AlignStep {
        grads,
        act,
        align,
        cosine,
    })
}
