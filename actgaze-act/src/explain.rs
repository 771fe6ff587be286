//! Counterfactual relevance of an ACT policy for one frame (the paper's eqs. 2-3 and 8-9):
//! how much the predicted action chunk changes when a camera view is removed and when one block
//! of a view is blurred, normalized into camera weights `w` and within-view block distributions
//! `q`, and the map `w_c * q_c` over each view's 16x16 patch grid; with the policy's own
//! attention to the images for comparison.
//!
//! Blocks: the `4 x 4` grid of blocks of `4 x 4` patches (a patch is `side / 16` pixels; views
//! must be square with a side a multiple of 16). A block is replaced by a Gaussian blur
//! (`sigma_patches` patches) of the raw `[0, 1]` image, before normalization; a camera is
//! removed by setting its normalized image to zero (its dataset mean) or by blurring it whole.
//! All variants of a frame run as one batch.

use std::time::Instant;

use actgaze_core::relevance_norm::{RelevanceNorm, camera_weights, relevance_to_distribution};
use actgaze_core::{GRID, MultiViewImage, PATCHES_PER_VIEW};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{ActError, Result};
use crate::policy::{ActPolicy, l1_chunk_loss};

/// Patches per block side.
pub const BLOCK_PATCHES: usize = 4;
/// Blocks per view side (`G`).
pub const BLOCKS: usize = GRID / BLOCK_PATCHES;

/// What a response measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    /// `||chunk(variant) - chunk(clean)||^2` in normalized action space (the default).
    PredictionChange,
    /// `L1(variant) - L1(clean)` against the frame's action chunk (normalized).
    LossDifference,
}

/// How a whole camera is removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraIntervention {
    /// The normalized image set to zero.
    ZeroNormalized,
    /// The raw image blurred whole.
    Blur,
}

/// The estimate's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExplainOptions {
    /// The response.
    pub estimator: Estimator,
    /// The camera-level intervention.
    pub camera: CameraIntervention,
    /// Blur standard deviation in patches.
    pub sigma_patches: f32,
}

impl Default for ExplainOptions {
    fn default() -> Self {
        Self {
            estimator: Estimator::PredictionChange,
            camera: CameraIntervention::ZeroNormalized,
            sigma_patches: 1.0,
        }
    }
}

/// One frame's raw inputs.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Per camera (`input_features` order), `[3, side, side]` row-major in `[0, 1]`.
    pub images: Vec<Vec<f32>>,
    /// The raw state.
    pub state: Option<Vec<f32>>,
    /// The raw environment state.
    pub env_state: Option<Vec<f32>>,
    /// The raw action chunk `[chunk * action_dim]` (for [`Estimator::LossDifference`]).
    pub target: Option<Vec<f32>>,
    /// Which of its steps are padding `[chunk]`.
    pub is_pad: Option<Vec<bool>>,
}

/// One frame's relevance.
#[derive(Debug, Clone, Serialize)]
pub struct FrameRelevance {
    /// The response to removing each camera.
    pub camera_responses: Vec<f32>,
    /// Per camera, the response to blurring each block (row-major over the `G x G` blocks).
    pub block_responses: Vec<Vec<f32>>,
    /// Camera weights (sum to 1).
    pub w: Vec<f32>,
    /// Per camera, the distribution over its blocks.
    pub q: Vec<Vec<f32>>,
    /// Per camera, `w_c * q_c` spread over the 16x16 patches (256 values; all sum to 1).
    pub relevance: Vec<Vec<f32>>,
    /// Per camera, the policy's attention on its feature grid ([`crate::ActTrace::image_attention`]).
    pub attention: Vec<Vec<f32>>,
    /// Each camera's feature grid `[h, w]`.
    pub feature_grids: Vec<[usize; 2]>,
    /// Seconds of one clean forward (normalization included).
    pub forward_seconds: f64,
    /// Seconds of the relevance estimate (variants built, one batched forward, responses).
    pub relevance_seconds: f64,
}

/// The square sides of the policy's cameras, checked against the frame.
fn camera_sides(policy: &ActPolicy, frame: &Frame) -> Result<Vec<usize>> {
    let cams = policy.config.cameras_for(frame.images.len())?;
    let mut sides = Vec::with_capacity(cams.len());
    for ((name, [h, w]), img) in cams.iter().zip(&frame.images) {
        if h != w {
            return Err(ActError::Input(format!(
                "camera `{name}` is {h}x{w}; the relevance needs square views"
            )));
        }
        if *h == 0 || h % GRID != 0 {
            return Err(ActError::Input(format!(
                "camera `{name}`: image side {h} is not a positive multiple of {GRID}"
            )));
        }
        if img.len() != 3 * h * w {
            return Err(ActError::Input(format!(
                "camera `{name}`: {} values for [3, {h}, {w}]",
                img.len()
            )));
        }
        sides.push(*h);
    }
    Ok(sides)
}

/// `image` (`[3, side, side]`) with the pixel rectangle `(y0, x0, y1, x1)` blurred.
fn blurred(
    image: &[f32],
    side: usize,
    rect: (usize, usize, usize, usize),
    sigma: f32,
) -> Result<Vec<f32>> {
    let mut view = MultiViewImage::from_vec(1, side, image.to_vec())
        .map_err(|e| ActError::Input(e.to_string()))?;
    view.blur_region(0, rect, sigma)
        .map_err(|e| ActError::Input(e.to_string()))?;
    Ok(view.into_vec())
}

/// The variant rows: 0 clean, `1 + k` camera `k` removed, `1 + C + k * G^2 + b` block `b` of
/// camera `k` blurred.
fn n_variants(cams: usize) -> usize {
    1 + cams + cams * BLOCKS * BLOCKS
}

/// Per camera, the raw `[N, 3, side, side]` batch of all variants, flat.
fn variant_images(frame: &Frame, sides: &[usize], opts: &ExplainOptions) -> Result<Vec<Vec<f32>>> {
    let cams = sides.len();
    let mut out = Vec::with_capacity(cams);
    for (c, (img, &side)) in frame.images.iter().zip(sides).enumerate() {
        let patch = side / GRID;
        let sigma = opts.sigma_patches * patch as f32;
        let mut rows = Vec::with_capacity(n_variants(cams) * img.len());
        rows.extend_from_slice(img);
        for k in 0..cams {
            if k == c && opts.camera == CameraIntervention::Blur {
                rows.extend(blurred(img, side, (0, 0, side, side), sigma)?);
            } else {
                rows.extend_from_slice(img);
            }
        }
        let bp = BLOCK_PATCHES * patch;
        for k in 0..cams {
            for b in 0..BLOCKS * BLOCKS {
                if k == c {
                    let (i, j) = (b / BLOCKS, b % BLOCKS);
                    let rect = (i * bp, j * bp, (i + 1) * bp, (j + 1) * bp);
                    rows.extend(blurred(img, side, rect, sigma)?);
                } else {
                    rows.extend_from_slice(img);
                }
            }
        }
        out.push(rows);
    }
    Ok(out)
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// `v` repeated `n` times as `[n, len]`.
fn repeated(v: &[f32], n: usize, device: &Device) -> Tensor<2> {
    let data = (0..n).flat_map(|_| v.iter().copied()).collect();
    tensor(data, [n, v.len()], device)
}

/// The normalized action chunks of the `N` variant rows of `raw` (per camera `[N, 3, s, s]`)
/// and the trace; with `zero_cameras`, row `1 + c` gets camera `c`'s normalized image zeroed.
fn chunks(
    policy: &ActPolicy,
    raw: Vec<Vec<f32>>,
    sides: &[usize],
    frame: &Frame,
    zero_cameras: bool,
) -> Result<(Tensor<3>, crate::ActTrace)> {
    let device = policy.model.decoder_pos_embed.device();
    let n = raw
        .first()
        .map_or(1, |r| r.len() / (3 * sides[0] * sides[0]));
    let images: Vec<Tensor<4>> = raw
        .into_iter()
        .zip(sides)
        .map(|(r, &s)| tensor(r, [n, 3, s, s], &device))
        .collect();
    let state = frame.state.as_ref().map(|s| repeated(s, n, &device));
    let env = frame.env_state.as_ref().map(|s| repeated(s, n, &device));
    let (mut images, state, env) = policy.normalize_inputs(&images, state, env)?;
    if zero_cameras {
        for (c, img) in images.iter_mut().enumerate() {
            let keep: Vec<f32> = (0..n).map(|r| if r == 1 + c { 0.0 } else { 1.0 }).collect();
            *img = img.clone() * tensor(keep, [n, 1, 1, 1], &device);
        }
    }
    let trace = policy.forward_normalized(&images, state, env)?;
    Ok((trace.actions.clone(), trace))
}

/// The response of every variant row (row 0, the clean one, gives 0).
fn responses(
    policy: &ActPolicy,
    actions: Tensor<3>,
    frame: &Frame,
    estimator: Estimator,
) -> Result<Vec<f32>> {
    let [n, chunk, dim] = actions.dims();
    let device = actions.device();
    let r = match estimator {
        Estimator::PredictionChange => {
            let clean = actions.clone().narrow(0, 0, 1);
            (actions - clean)
                .powi_scalar(2)
                .reshape([n, chunk * dim])
                .sum_dim(1)
                .reshape([n])
        }
        Estimator::LossDifference => {
            let target = frame.target.as_ref().ok_or_else(|| {
                ActError::Input("the loss difference needs the frame's action chunk".into())
            })?;
            if target.len() != chunk * dim {
                return Err(ActError::Input(format!(
                    "{} target values for a chunk of [{chunk}, {dim}]",
                    target.len()
                )));
            }
            let target = repeated(target, n, &device).reshape([n, chunk, dim]);
            let target = policy.normalize_actions(target)?;
            let pad = match &frame.is_pad {
                Some(p) if p.len() == chunk => {
                    let data = (0..n)
                        .flat_map(|_| p.iter().copied())
                        .collect::<Vec<bool>>();
                    Some(Tensor::<2, Bool>::from_data(
                        TensorData::new(data, [n, chunk]),
                        &device,
                    ))
                }
                Some(p) => {
                    return Err(ActError::Input(format!(
                        "{} is_pad values for a chunk of {chunk}",
                        p.len()
                    )));
                }
                None => None,
            };
            let loss = l1_chunk_loss(actions, target, pad)?;
            let clean = loss.clone().narrow(0, 0, 1);
            loss - clean
        }
    };
    r.into_data()
        .try_into_vec::<f32>()
        .map_err(|e| ActError::Input(format!("responses: {e:?}")))
}

/// `w_c * q_c[block]` spread evenly over each block's patches: `[256]` per camera.
pub fn relevance_maps(w: &[f32], q: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let per_block = (BLOCK_PATCHES * BLOCK_PATCHES) as f32;
    w.iter()
        .zip(q)
        .map(|(wc, qc)| {
            (0..PATCHES_PER_VIEW)
                .map(|p| {
                    let (r, c) = (p / GRID, p % GRID);
                    wc * qc[(r / BLOCK_PATCHES) * BLOCKS + c / BLOCK_PATCHES] / per_block
                })
                .collect()
        })
        .collect()
}

/// A `[h * w]` feature-grid map repeated onto the 16x16 patch grid (patch `(r, c)` takes cell
/// `(r * h / 16, c * w / 16)`).
pub fn upsample_to_patches(values: &[f32], [h, w]: [usize; 2]) -> Vec<f32> {
    (0..PATCHES_PER_VIEW)
        .map(|p| {
            let (r, c) = (p / GRID, p % GRID);
            values[(r * h / GRID) * w + c * w / GRID]
        })
        .collect()
}

/// The counterfactual relevance of `frame` (see the module docs).
///
/// # Errors
/// [`ActError::Input`] when the frame does not fit the policy (a camera not square or its side
/// not a multiple of 16, a missing state or action chunk for the loss difference).
pub fn explain_frame(
    policy: &ActPolicy,
    frame: &Frame,
    opts: &ExplainOptions,
) -> Result<FrameRelevance> {
    let sides = camera_sides(policy, frame)?;
    let cams = sides.len();
    if cams == 0 {
        return Err(ActError::Input(
            "the policy has no cameras to explain".into(),
        ));
    }
    let start = Instant::now();
    let (_, clean) = chunks(policy, frame.images.clone(), &sides, frame, false)?;
    let attention_t = clean.image_attention();
    let forward_seconds = start.elapsed().as_secs_f64();
    let mut attention = Vec::with_capacity(cams);
    for a in attention_t {
        attention.push(
            a.into_data()
                .try_into_vec::<f32>()
                .map_err(|e| ActError::Input(format!("attention: {e:?}")))?,
        );
    }
    let start = Instant::now();
    let raw = variant_images(frame, &sides, opts)?;
    let zero = opts.camera == CameraIntervention::ZeroNormalized;
    let (actions, _) = chunks(policy, raw, &sides, frame, zero)?;
    let r = responses(policy, actions, frame, opts.estimator)?;
    let relevance_seconds = start.elapsed().as_secs_f64();
    let camera_responses = r[1..=cams].to_vec();
    let block_responses: Vec<Vec<f32>> = r[1 + cams..]
        .chunks(BLOCKS * BLOCKS)
        .map(<[f32]>::to_vec)
        .collect();
    let norm = RelevanceNorm::default();
    let w = camera_weights(&camera_responses, norm);
    let q: Vec<Vec<f32>> = block_responses
        .iter()
        .map(|b| relevance_to_distribution(b, norm))
        .collect();
    Ok(FrameRelevance {
        relevance: relevance_maps(&w, &q),
        camera_responses,
        block_responses,
        w,
        q,
        attention,
        feature_grids: clean.feature_grids,
        forward_seconds,
        relevance_seconds,
    })
}
