//! Micro-batched training steps (Stage I and the base continuation: [`action_grads`]; Stage III
//! and the joint ablation: [`refine_grads`]). A batch is split into `shards` contiguous micro-batches whose
//! forward and backward passes run one after the other; the gradients are summed in shard
//! order. Each shard's loss is its mean scaled by `len / batch`, so the sum is the gradient of
//! the full batch's mean loss, up to float summation order.
//!
//! Why: on burn-flex a Stage I step at batch 16 takes about 1.1 s whole and about 0.68 s as
//! eight micro-batches of two frames (measured with one thread and with two: the gain is the
//! same, so it comes from the smaller per-op tensors — the ViT's attention probabilities
//! `[frames * 3 * heads, 256, 256]` stay in cache — not from threads). The shards are not run
//! on parallel threads: two concurrent backward passes through burn's autodiff deadlocked on its
//! graph lock. The numbers depend on `shards` only.

use actgaze_gaze::alignment_loss;
use actgaze_policy::{FlowSample, LanguageTokens, Observation, PolicyNet};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

use crate::error::Result;
use crate::grads::combine;
use crate::pcgrad::pcgrad;

/// The `[start, start + len)` slice of an observation and its flow draw.
pub fn slice(
    obs: &Observation,
    flow: &FlowSample,
    start: usize,
    len: usize,
) -> (Observation, FlowSample) {
    (
        Observation {
            images: obs.images.clone().narrow(0, start, len),
            state: obs.state.clone().narrow(0, start, len),
            language: LanguageTokens {
                ids: obs.language.ids.clone().narrow(0, start, len),
                padding: obs.language.padding.clone().narrow(0, start, len),
            },
        },
        FlowSample {
            actions: flow.actions.clone().narrow(0, start, len),
            t: flow.t.clone().narrow(0, start, len),
            noise: flow.noise.clone().narrow(0, start, len),
        },
    )
}

/// `(start, len)` of `shards` near-equal contiguous slices of `batch` (fewer when the batch is
/// smaller than `shards`).
pub fn bounds(batch: usize, shards: usize) -> Vec<(usize, usize)> {
    let n = shards.clamp(1, batch.max(1));
    (0..n)
        .map(|i| {
            let start = i * batch / n;
            (start, (i + 1) * batch / n - start)
        })
        .filter(|&(_, len)| len > 0)
        .collect()
}

/// The gradient of the batch-mean action loss and the loss value, computed over `shards`
/// micro-batches in order.
///
/// # Errors
/// Policy shape errors.
pub fn action_grads(
    net: &PolicyNet,
    obs: &Observation,
    flow: &FlowSample,
    shards: usize,
) -> Result<(GradientsParams, f32)> {
    let batch = flow.batch_size();
    let parts = bounds(batch, shards);
    let mut total: Option<GradientsParams> = None;
    let mut value = 0.0f32;
    for &(start, len) in &parts {
        let (o, f) = if parts.len() == 1 {
            (obs.clone(), flow.clone())
        } else {
            slice(obs, flow, start, len)
        };
        let loss: Tensor<1> = net
            .loss(&o, &f)?
            .mean()
            .mul_scalar(len as f32 / batch as f32);
        value += loss.clone().into_scalar_f32();
        let g = GradientsParams::from_grads(loss.backward(), net);
        total = Some(match total {
            None => g,
            Some(acc) => combine(net, acc, 1.0, g, 1.0),
        });
    }
    Ok((total.unwrap_or_default(), value))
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
    obs: &Observation,
    flow: &FlowSample,
    g_hat: Tensor<2>,
    lambda: f32,
    use_pcgrad: bool,
    shards: usize,
) -> Result<AlignStep> {
    let batch = flow.batch_size();
    let parts = bounds(batch, shards);
    let add = |acc: Option<GradientsParams>, g: GradientsParams| {
        Some(match acc {
            None => g,
            Some(acc) => combine(net, acc, 1.0, g, 1.0),
        })
    };
    let (mut g_act, mut g_align, mut g_sum) = (None, None, None);
    let (mut act, mut align) = (0.0f32, 0.0f32);
    for &(start, len) in &parts {
        let (o, f, g) = if parts.len() == 1 {
            (obs.clone(), flow.clone(), g_hat.clone())
        } else {
            let (o, f) = slice(obs, flow, start, len);
            (o, f, g_hat.clone().narrow(0, start, len))
        };
        let scale = len as f32 / batch as f32;
        let terms = |o: &Observation| -> Result<(Tensor<1>, Tensor<1>)> {
            let out = net.loss(o, &f)?;
            let l_act = out.per_sample.mean().mul_scalar(scale);
            let l_align = alignment_loss(out.alpha, g.clone())?
                .mean()
                .mul_scalar(lambda * scale);
            Ok((l_act, l_align))
        };
        let (l_act, l_align) = terms(&o)?;
        act += l_act.clone().into_scalar_f32();
        align += l_align.clone().into_scalar_f32();
        if !use_pcgrad {
            g_sum = add(
                g_sum,
                GradientsParams::from_grads((l_act + l_align).backward(), net),
            );
            continue;
        }
        g_act = add(g_act, GradientsParams::from_grads(l_act.backward(), net));
        drop(l_align);
        let (_, l_align) = terms(&o)?;
        g_align = add(
            g_align,
            GradientsParams::from_grads(l_align.backward(), net),
        );
    }
    let (grads, cosine) = if use_pcgrad {
        let (grads, stats) = pcgrad(net, g_act.unwrap_or_default(), g_align.unwrap_or_default());
        (grads, Some(stats.cosine()))
    } else {
        (g_sum.unwrap_or_default(), None)
    };
    Ok(AlignStep {
        grads,
        act,
        align,
        cosine,
    })
}

trait ScalarF32 {
    fn into_scalar_f32(self) -> f32;
}

impl ScalarF32 for Tensor<1> {
    fn into_scalar_f32(self) -> f32 {
        self.try_into_vec_as::<f32>().expect("f32 scalar")[0]
    }
}

#[cfg(test)]
mod tests {
    use super::bounds;

    #[test]
    fn bounds_cover_the_batch_in_order() {
        assert_eq!(bounds(16, 2), vec![(0, 8), (8, 8)]);
        assert_eq!(bounds(5, 2), vec![(0, 2), (2, 3)]);
        assert_eq!(bounds(3, 8), vec![(0, 1), (1, 1), (2, 1)]);
        assert_eq!(bounds(7, 1), vec![(0, 7)]);
    }
}
