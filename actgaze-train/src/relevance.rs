//! Counterfactual relevance (the paper's cf_relevance equation):
//! `r_t(S) = L_act(I(I_t; S)) - L_act(I_t)`, evaluated by the frozen policy under identical state,
//! instruction, flow time `t`, noise, noisy action `x_t` and target velocity `u`, so the only
//! difference between a variant and the clean frame is the visual evidence in `S`.
//!
//! Variants of a batch of `B` frames: the clean frame, `V` camera masks (`S` = a whole view) and
//! `V * K` blurred candidate blocks (`S` = one sampled 2x2-patch block of one view). The ViT
//! encodes views independently, so a variant's tokens are the clean tokens with one view
//! replaced: a masked view is the same image for every frame and is encoded once per batch; a
//! blurred view is encoded alone; every other view reuses the clean tokens. All variants go
//! through the action expert in one batched loss call.

use actgaze_core::config::GazeConfig;
use actgaze_core::normalize::{camera_weights, relevance_to_distribution};
use actgaze_core::{CandidateSet, Intervention, MaskFill, MultiViewImage};
use actgaze_policy::{FlowSample, Observation, PolicyNet, TokenObservation};
use actgaze_vision::splice_view;
use burn::tensor::{Tensor, TensorData};
use rand::Rng;

use crate::error::Result;

/// The relevance targets of one batch.
#[derive(Debug, Clone)]
pub struct Relevance {
    /// Clean per-sample action loss `L_act(I_t)`, `[B]`.
    pub clean_loss: Vec<f32>,
    /// Camera-level responses `r_t(view v)`, `[B][V]`.
    pub r_view: Vec<Vec<f32>>,
    /// Patch-level responses `r_t(S_{v,k})`, `[B][V][K]`.
    pub r_block: Vec<Vec<Vec<f32>>>,
    /// Sampled candidate indices into the candidate set, `[B][V][K]`.
    pub sampled: Vec<Vec<Vec<usize>>>,
    /// `q_{t,v}`: within-view candidate distributions, `[B][V][K]`.
    pub q: Vec<Vec<Vec<f32>>>,
    /// `w_{t,v}`: camera weights, `[B][V]`.
    pub w: Vec<Vec<f32>>,
    /// Clean vision tokens `[B, V * 256, D]` (for the gaze head).
    pub clean_tokens: Tensor<3>,
}

/// How the interventions are made.
#[derive(Debug, Clone)]
pub struct InterventionSpec {
    /// Candidate blocks.
    pub candidates: CandidateSet,
    /// Candidates per view (`K`).
    pub k: usize,
    /// Fill of a masked view.
    pub fill: MaskFill,
    /// Blur sigma in pixels.
    pub sigma: f32,
    /// Draws of `(t, noise)` averaged per estimate (`M`).
    pub draws: usize,
    /// Normalization of responses.
    pub norm: actgaze_core::normalize::RelevanceNorm,
}

impl InterventionSpec {
    /// The spec of a `[gaze]` config for images of `side` pixels; `fill_mean` is the dataset's
    /// mean colour (used when `mask_fill = "dataset_mean"`).
    ///
    /// # Errors
    /// Core errors for an invalid candidate set.
    pub fn from_config(g: &GazeConfig, side: usize, fill_mean: [f32; 3]) -> Result<Self> {
        Ok(InterventionSpec {
            candidates: CandidateSet::new(g.block, g.stride)?,
            k: g.k,
            fill: g.mask_fill.resolve(fill_mean),
            sigma: g.blur_sigma_patches * (side / actgaze_core::GRID) as f32,
            draws: g.draws,
            norm: g.relevance_norm,
        })
    }
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.try_into_vec_as::<f32>().expect("f32 tensor")
}

/// Stacks `parts` along the batch axis of token observations.
fn stack(obs: &Observation, tokens: Vec<Tensor<3>>) -> TokenObservation {
    let n = tokens.len();
    TokenObservation {
        vision_tokens: Tensor::cat(tokens, 0),
        state: obs.state.clone().repeat_dim(0, n),
        language: obs.language.repeat_batch(n),
    }
}

/// Estimates the relevance of every variant of a batch.
///
/// `images` are the host frames of `obs` (the same frames, `[V, 3, side, side]` each); `flows`
/// are the `M` draws of `(t, noise)` whose losses are averaged. The policy must be the frozen
/// inference copy (no autodiff).
///
/// # Errors
/// Policy and intervention errors.
// The variant loops index frames, views and candidates together; iterators would hide that.
#[allow(clippy::needless_range_loop)]
pub fn estimate(
    net: &PolicyNet,
    obs: &Observation,
    images: &[MultiViewImage],
    flows: &[FlowSample],
    spec: &InterventionSpec,
    rng: &mut impl Rng,
) -> Result<Relevance> {
    let b = images.len();
    let views = net.views();
    let [_, _, _, side, _] = obs.images.dims();
    let device = obs.images.device();
    let clean_tokens = net.encode_vision(obs.images.clone())?;

    // Camera level: one masked image per view, encoded once and shared by the whole batch.
    let mut variant_tokens = vec![clean_tokens.clone()];
    for v in 0..views {
        let mut masked = MultiViewImage::zeros(1, side)?;
        masked.mask_view(0, spec.fill)?;
        let pixels = Tensor::<5>::from_data(
            TensorData::new(masked.into_vec(), [1, 1, 3, side, side]),
            &device,
        );
        let view_tokens = net.encode_views(pixels, &[v])?.repeat_dim(0, b);
        variant_tokens.push(splice_view(clean_tokens.clone(), v, view_tokens)?);
    }

    // Patch level: K sampled blocks per view and frame; each blurred view encoded alone.
    let sampled: Vec<Vec<Vec<usize>>> = (0..b)
        .map(|_| {
            (0..views)
                .map(|_| spec.candidates.sample(spec.k, rng))
                .collect()
        })
        .collect::<std::result::Result<_, _>>()?;
    for v in 0..views {
        for k in 0..spec.k {
            let mut pixels = Vec::with_capacity(b * 3 * side * side);
            for (i, img) in images.iter().enumerate() {
                let mut one = MultiViewImage::from_vec(1, side, img.view(v).to_vec())?;
                let candidate = spec.candidates.as_slice()[sampled[i][v][k]];
                one.apply(&Intervention::BlurRegion {
                    view: 0,
                    candidate,
                    sigma: spec.sigma,
                })?;
                pixels.extend_from_slice(one.as_slice());
            }
            let pixels =
                Tensor::<5>::from_data(TensorData::new(pixels, [b, 1, 3, side, side]), &device);
            let view_tokens = net.encode_views(pixels, &[v])?;
            variant_tokens.push(splice_view(clean_tokens.clone(), v, view_tokens)?);
        }
    }

    // One batched loss call per (t, noise) draw over all 1 + V + V*K variants.
    let n_variants = variant_tokens.len();
    let batched = stack(obs, variant_tokens);
    let mut losses = vec![0.0f32; n_variants * b];
    for flow in flows {
        let per = to_vec(
            net.loss_from_tokens(&batched, &flow.repeat_batch(n_variants))?
                .per_sample,
        );
        for (acc, l) in losses.iter_mut().zip(per) {
            *acc += l / flows.len() as f32;
        }
    }
    let loss = |variant: usize, frame: usize| losses[variant * b + frame];
    let clean_loss: Vec<f32> = (0..b).map(|i| loss(0, i)).collect();
    let r_view: Vec<Vec<f32>> = (0..b)
        .map(|i| (0..views).map(|v| loss(1 + v, i) - clean_loss[i]).collect())
        .collect();
    let r_block: Vec<Vec<Vec<f32>>> = (0..b)
        .map(|i| {
            (0..views)
                .map(|v| {
                    (0..spec.k)
                        .map(|k| loss(1 + views + v * spec.k + k, i) - clean_loss[i])
                        .collect()
                })
                .collect()
        })
        .collect();
    // q_{t,v,k}: normalized within each view's candidate set; w_{t,v}: over views.
    let q = r_block
        .iter()
        .map(|views| {
            views
                .iter()
                .map(|r| relevance_to_distribution(r, spec.norm))
                .collect()
        })
        .collect();
    let w = r_view
        .iter()
        .map(|r| camera_weights(r, spec.norm))
        .collect();
    Ok(Relevance {
        clean_loss,
        r_view,
        r_block,
        sampled,
        q,
        w,
        clean_tokens,
    })
}
