//! Counterfactual relevance (eq. 2 of the paper):
//! `r_t(S) = L_act(I(I_t; S)) - L_act(I_t)`, evaluated by the frozen policy under identical state,
//! instruction, flow time `t`, noise, noisy action `x_t` and target velocity `u`, so the only
//! difference between a variant and the clean frame is the visual evidence in `S`. With
//! `[gaze] estimator = "prediction_change"` the response is instead the change of the predicted
//! velocity, the appendix's predictive value (eqs. 8-9; [`RelevanceEstimator`]).
//!
//! Variants of a batch of `B` frames: the clean frame, `V` camera masks (`S` = a whole view) and
//! `V * K` blurred candidate blocks (`S` = one sampled 2x2-patch block of one view). The ViT
//! encodes views independently, so a variant's tokens are the clean tokens with one view
//! replaced: a masked view is the same image for every frame and is encoded once per batch; a
//! blurred view is encoded alone (all `V * K` of them in one encoder call); every other view
//! reuses the clean tokens. All variants go
//! through the action expert in one batched loss call, whose prefix keys and values are the
//! clean ones with only the changed view's rows recomputed ([`VariantPath::SplicedKeys`]).

use actgaze_core::config::{GazeConfig, RelevanceEstimator};
use actgaze_core::relevance_norm::{camera_weights, relevance_to_distribution};
use actgaze_core::{CandidateSet, Intervention, MaskFill, MultiViewImage, PATCHES_PER_VIEW};
use actgaze_policy::{FlowSample, Observation, PolicyNet, TokenObservation, ViewChange};
use actgaze_vision::splice_view;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;

use crate::error::Result;
use crate::parallel::{bounds, run_parts, slice_flow, slice_observation};
use actgaze_vision::to_vec;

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
    pub norm: actgaze_core::relevance_norm::RelevanceNorm,
    /// How a variant's response is measured.
    pub estimator: RelevanceEstimator,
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
            estimator: g.estimator,
        })
    }
}

/// Fixed groups of frames whose variants are estimated on separate threads (a constant, so the
/// numbers do not depend on the thread count).
pub const CHUNKS: usize = 2;

/// How the action expert scores the variants. Both give the same losses up to float rounding
/// (`tests::spliced_keys_give_the_full_prefix_losses`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VariantPath {
    /// Each variant's prefix keys and values are the clean ones with the changed view's 256
    /// rows recomputed ([`PolicyNet::variant_cache`]); needs token-local prefix keys (no prefix
    /// layers).
    SplicedKeys,
    /// Each variant's full vision tokens are spliced and its whole prefix is re-encoded.
    FullPrefix,
}

/// How [`estimate_with`] runs.
#[derive(Debug, Clone)]
pub struct EstimateOptions {
    /// How the action expert scores the variants.
    pub path: VariantPath,
    /// The clean frames' vision tokens `[B, V * 256, D]`, made by the same frozen ViT (a run's
    /// [`crate::token_cache`]); the estimate then encodes only the blurred views. `None`
    /// encodes the clean views too.
    pub clean_tokens: Option<Tensor<3>>,
}

impl EstimateOptions {
    /// The faster path `net` allows, the clean views encoded.
    pub fn for_net(net: &PolicyNet) -> Self {
        EstimateOptions {
            path: VariantPath::for_net(net),
            clean_tokens: None,
        }
    }
}

impl VariantPath {
    /// The faster path the network allows.
    pub fn for_net(net: &PolicyNet) -> Self {
        if net.token_local_prefix() {
            VariantPath::SplicedKeys
        } else {
            VariantPath::FullPrefix
        }
    }
}

/// `sampled[frame][view]`: `K` candidate indices per view and frame.
///
/// # Errors
/// Core errors when `K` exceeds the candidate set.
pub fn sample_candidates(
    frames: usize,
    views: usize,
    spec: &InterventionSpec,
    rng: &mut impl Rng,
) -> Result<Vec<Vec<Vec<usize>>>> {
    Ok((0..frames)
        .map(|_| {
            (0..views)
                .map(|_| spec.candidates.sample(spec.k, rng))
                .collect()
        })
        .collect::<std::result::Result<_, _>>()?)
}

/// Camera-level changes: view `v` masked, one image encoded once and shared by every frame
/// (tokens `[1, 256, D]`), for `v` in `0..V`.
///
/// # Errors
/// Image and encoder errors.
pub fn masked_changes(
    net: &PolicyNet,
    side: usize,
    spec: &InterventionSpec,
    device: &Device,
) -> Result<Vec<ViewChange>> {
    (0..net.views())
        .map(|view| {
            let mut masked = MultiViewImage::zeros(1, side)?;
            masked.mask_view(0, spec.fill)?;
            let pixels = Tensor::<5>::from_data(
                TensorData::new(masked.into_vec(), [1, 1, 3, side, side]),
                device,
            );
            Ok(ViewChange {
                view,
                tokens: net.encode_views(pixels, &[view])?,
            })
        })
        .collect()
}

/// The blurred views of the patch-level variants, as one batch for the encoder.
#[derive(Debug, Clone)]
pub struct BlurredViews {
    /// `[B, V * K, 3, side, side]`: slot `v * K + k` is view `v` of every frame with its sampled
    /// block `sampled[frame][v][k]` blurred.
    pub pixels: Tensor<5>,
    /// The view of each slot (`v` for slot `v * K + k`).
    pub views: Vec<usize>,
}

/// The host blur of the patch-level variants (see [`BlurredViews`]).
///
/// # Errors
/// Image errors.
pub fn blurred_views(
    images: &[MultiViewImage],
    sampled: &[Vec<Vec<usize>>],
    spec: &InterventionSpec,
    views: usize,
    device: &Device,
) -> Result<BlurredViews> {
    let b = images.len();
    let side = images.first().map_or(0, MultiViewImage::side);
    let slots: Vec<(usize, usize)> = (0..views)
        .flat_map(|v| (0..spec.k).map(move |k| (v, k)))
        .collect();
    let mut pixels = Vec::with_capacity(b * slots.len() * 3 * side * side);
    for (img, frame) in images.iter().zip(sampled) {
        for &(v, k) in &slots {
            let mut one = MultiViewImage::from_vec(1, side, img.view(v).to_vec())?;
            let candidate = spec.candidates.as_slice()[frame[v][k]];
            one.apply(&Intervention::BlurRegion {
                view: 0,
                candidate,
                sigma: spec.sigma,
            })?;
            pixels.extend_from_slice(one.as_slice());
        }
    }
    Ok(BlurredViews {
        pixels: Tensor::<5>::from_data(
            TensorData::new(pixels, [b, slots.len(), 3, side, side]),
            device,
        ),
        views: slots.iter().map(|&(v, _)| v).collect(),
    })
}

/// Encodes the blurred views, all `V * K` slots in one encoder call (each view alone: the
/// other views keep their clean tokens).
///
/// # Errors
/// Encoder errors.
pub fn blurred_changes(net: &PolicyNet, blurred: &BlurredViews) -> Result<Vec<ViewChange>> {
    let tokens = net.encode_views(blurred.pixels.clone(), &blurred.views)?;
    Ok(blurred
        .views
        .iter()
        .enumerate()
        .map(|(slot, &view)| ViewChange {
            view,
            tokens: tokens
                .clone()
                .narrow(1, slot * PATCHES_PER_VIEW, PATCHES_PER_VIEW),
        })
        .collect())
}

/// Per-sample responses of the clean batch and its variants, averaged over the `M` flow draws:
/// `[(1 + changes.len()) * B]`, variant-major (clean first). With
/// [`RelevanceEstimator::LossDifference`] each is the action loss `L_act`; with
/// [`RelevanceEstimator::PredictionChange`] the mean squared change of the predicted velocity
/// from the clean one's under the same draw (0 for the clean rows), so that either way a
/// variant's response minus the clean one's is its `r_t(S)`.
///
/// # Errors
/// Policy errors (including [`VariantPath::SplicedKeys`] on a network with prefix layers).
pub fn variant_losses(
    net: &PolicyNet,
    obs: &Observation,
    clean_tokens: &Tensor<3>,
    changes: &[ViewChange],
    flows: &[FlowSample],
    path: VariantPath,
    estimator: RelevanceEstimator,
) -> Result<Vec<f32>> {
    let b = obs.batch_size();
    let n = 1 + changes.len();
    let tokens = obs.with_tokens(clean_tokens.clone());
    let mut losses = vec![0.0f32; n * b];
    let mut add = |out: actgaze_policy::LossOutput| {
        let per = match estimator {
            RelevanceEstimator::LossDifference => out.per_sample,
            RelevanceEstimator::PredictionChange => {
                let [_, h, a] = out.velocity.dims();
                let v = out.velocity.reshape([n, b, h * a]);
                let clean = v.clone().narrow(0, 0, 1);
                (v - clean).square().mean_dim(2).reshape([n * b])
            }
        };
        for (acc, l) in losses.iter_mut().zip(to_vec(per)) {
            *acc += l / flows.len() as f32;
        }
    };
    match path {
        VariantPath::SplicedKeys => {
            let cache = net.variant_cache(&net.prefix_from_tokens(&tokens)?, changes)?;
            for flow in flows {
                add(net.loss(&cache, &flow.repeat_batch(n))?);
            }
        }
        VariantPath::FullPrefix => {
            let mut variants = vec![clean_tokens.clone()];
            for change in changes {
                let fresh = if change.tokens.dims()[0] == b {
                    change.tokens.clone()
                } else {
                    change.tokens.clone().repeat_dim(0, b)
                };
                variants.push(splice_view(clean_tokens.clone(), change.view, fresh)?);
            }
            let prefix = net.prefix_from_tokens(&stack(obs, variants))?;
            for flow in flows {
                add(net.loss(&prefix, &flow.repeat_batch(n))?);
            }
        }
    }
    Ok(losses)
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

/// Estimates the relevance of every variant of a batch, by the faster [`VariantPath`] the
/// network allows.
///
/// `images` are the host frames of `obs` (the same frames, `[V, 3, side, side]` each); `flows`
/// are the `M` draws of `(t, noise)` whose losses are averaged. The policy must be the frozen
/// inference copy (no autodiff).
///
/// # Errors
/// Policy and intervention errors.
pub fn estimate(
    net: &PolicyNet,
    obs: &Observation,
    images: &[MultiViewImage],
    flows: &[FlowSample],
    spec: &InterventionSpec,
    rng: &mut impl Rng,
) -> Result<Relevance> {
    estimate_with(
        net,
        obs,
        images,
        flows,
        spec,
        rng,
        EstimateOptions::for_net(net),
    )
}

/// [`estimate`] with chosen [`EstimateOptions`]: a [`VariantPath`], and clean tokens a cache
/// already holds.
///
/// # Errors
/// Policy and intervention errors.
// The variant loops index frames, views and candidates together; iterators would hide that.
#[allow(clippy::needless_range_loop)]
pub fn estimate_with(
    net: &PolicyNet,
    obs: &Observation,
    images: &[MultiViewImage],
    flows: &[FlowSample],
    spec: &InterventionSpec,
    rng: &mut impl Rng,
    options: EstimateOptions,
) -> Result<Relevance> {
    let EstimateOptions { path, clean_tokens } = options;
    let b = images.len();
    let views = net.views();
    let [_, _, _, side, _] = obs.images.dims();
    let device = obs.images.device();
    // Variant order: clean, V masked views, then V * K blurred blocks (view-major).
    let masked = masked_changes(net, side, spec, &device)?;
    let sampled = sample_candidates(b, views, spec, rng)?;
    // The frames in CHUNKS fixed groups, each on its own thread (inference: no shared graph).
    let chunks = bounds(b, CHUNKS);
    let per_chunk = run_parts(&chunks, |start, len| {
        let whole = chunks.len() == 1;
        let (o, fl) = if whole {
            (obs.clone(), flows.to_vec())
        } else {
            (
                slice_observation(obs, start, len),
                flows.iter().map(|f| slice_flow(f, start, len)).collect(),
            )
        };
        let clean = match &clean_tokens {
            Some(t) if whole => t.clone(),
            Some(t) => t.clone().narrow(0, start, len),
            None => net.encode_vision(o.images.clone())?,
        };
        let range = start..start + len;
        let blurred = blurred_views(
            &images[range.clone()],
            &sampled[range],
            spec,
            views,
            &device,
        )?;
        let mut changes = masked.clone();
        changes.extend(blurred_changes(net, &blurred)?);
        let losses = variant_losses(net, &o, &clean, &changes, &fl, path, spec.estimator)?;
        Ok((clean, losses))
    })?;
    // loss(variant, frame), from its chunk's variant-major losses.
    let mut frame_losses: Vec<Vec<f32>> = Vec::with_capacity(b);
    let mut tokens = Vec::with_capacity(chunks.len());
    for (&(_, len), (clean, losses)) in chunks.iter().zip(per_chunk) {
        let n = losses.len() / len;
        frame_losses.extend((0..len).map(|i| (0..n).map(|v| losses[v * len + i]).collect()));
        tokens.push(clean);
    }
    let clean_tokens = if tokens.len() == 1 {
        tokens.remove(0)
    } else {
        Tensor::cat(tokens, 0)
    };
    let loss = |variant: usize, frame: usize| frame_losses[frame][variant];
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
