//! The gaze loss of Stage II (eq. 3 of the paper) and the camera-mass term:
//!
//! ```text
//! L_gaze = - sum_v w_{t,v} sum_k q_{t,v,k} log q_hat_{t,v,k}          (paper)
//!          - camera_mass_weight * sum_v w_{t,v} log m_{t,v}            (camera-mass term)
//! ```
//!
//! averaged over the batch, where `q_hat_{t,v}` is the softmax over the K sampled candidates of
//! their log-sum-exp scores and `m_{t,v} = sum_{p in view v} g_hat_p` the per-view mass of the gaze
//! map. The paper's within-view term alone cannot teach how to split mass between views (each
//! `q_hat_{t,v}` is invariant to a constant added to one view's logits), hence the extra
//! cross-entropy between `w` and `m`; `camera_mass_weight = 0` is the paper-literal loss, and
//! then the logits of unsampled patches get no gradient at all.

use actgaze_core::PATCHES_PER_VIEW;
use actgaze_core::config::GazeConfig;
use burn::config::Config;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::candidates::{SampledCandidates, candidate_scores, logsumexp};
use crate::error::{GazeError, Result};
use crate::map::{check_valid, views_of};

/// The targets `q_{t,v,k}` and `w_{t,v}` of a batch, computed on the host (by
/// `actgaze_core::relevance_norm::relevance_to_distribution` and `camera_weights`) and validated here.
#[derive(Debug, Clone, PartialEq)]
pub struct GazeTargets {
    batch: usize,
    views: usize,
    k: usize,
    q: Vec<f32>,
    w: Vec<f32>,
}

impl GazeTargets {
    /// Tolerance on the sums of `q` and `w`.
    pub const SUM_TOLERANCE: f32 = 1e-4;

    /// `q` is `[batch, views, k]` and `w` is `[batch, views]`, both row-major.
    ///
    /// # Errors
    /// [`GazeError::Shape`] for wrong lengths; [`GazeError::Targets`] when a `q_{t,v}` or a
    /// `w_t` is not a distribution (negative or non-finite entries, sum off 1 by more than
    /// [`GazeTargets::SUM_TOLERANCE`]), naming the frame and view.
    pub fn new(batch: usize, views: usize, k: usize, q: Vec<f32>, w: Vec<f32>) -> Result<Self> {
        if batch == 0 || views == 0 || k == 0 || q.len() != batch * views * k {
            return Err(GazeError::shape(
                "q",
                format!("[{batch}, {views}, {k}] (non-empty)"),
                q.len(),
            ));
        }
        if w.len() != batch * views {
            return Err(GazeError::shape(
                "w",
                format!("[{batch}, {views}]"),
                w.len(),
            ));
        }
        let check = |what: &'static str, row: &[f32], place: String| -> Result<()> {
            let sum: f32 = row.iter().sum();
            if row.iter().any(|x| !x.is_finite() || *x < 0.0)
                || (sum - 1.0).abs() > Self::SUM_TOLERANCE
            {
                return Err(GazeError::targets(
                    what,
                    format!("{row:?} at {place} is not a distribution"),
                ));
            }
            Ok(())
        };
        for (i, row) in q.chunks(k).enumerate() {
            check("q", row, format!("frame {} view {}", i / views, i % views))?;
        }
        for (b, row) in w.chunks(views).enumerate() {
            check("w", row, format!("frame {b}"))?;
        }
        Ok(GazeTargets {
            batch,
            views,
            k,
            q,
            w,
        })
    }

    /// Frames.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Views per frame.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Candidates per view (K).
    pub fn k(&self) -> usize {
        self.k
    }

    /// The smallest values the two terms of [`GazeLoss`] can take on these targets, batch means:
    /// `(candidate floor, camera floor)` = `(mean_t sum_v w_{t,v} H(q_{t,v}), mean_t H(w_t))`,
    /// natural log. A cross-entropy is its target's entropy plus the KL divergence from the
    /// target to the prediction, so a term minus its floor is what the head still gets wrong;
    /// a term near `ln K` or `ln 3` says nothing by itself when the targets are that flat.
    pub fn entropy_floors(&self) -> (f64, f64) {
        let entropy = |row: &[f32]| -> f64 {
            row.iter()
                .filter(|&&p| p > 0.0)
                .map(|&p| -f64::from(p) * f64::from(p).ln())
                .sum()
        };
        let (mut candidate, mut camera) = (0.0, 0.0);
        for (q_t, w_t) in self
            .q
            .chunks(self.views * self.k)
            .zip(self.w.chunks(self.views))
        {
            camera += entropy(w_t);
            candidate += q_t
                .chunks(self.k)
                .zip(w_t)
                .map(|(q_v, &w_v)| f64::from(w_v) * entropy(q_v))
                .sum::<f64>();
        }
        let n = self.batch as f64;
        (candidate / n, camera / n)
    }

    /// `q` as a tensor.
    ///
    /// # Shapes
    /// - output: `[batch, views, k]`
    pub fn q(&self, device: &Device) -> Tensor<3> {
        Tensor::from_data(
            TensorData::new(self.q.clone(), [self.batch, self.views, self.k]),
            device,
        )
    }

    /// `w` as a tensor.
    ///
    /// # Shapes
    /// - output: `[batch, views]`
    pub fn w(&self, device: &Device) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(self.w.clone(), [self.batch, self.views]),
            device,
        )
    }
}

/// Configuration of a [`GazeLoss`].
#[derive(Config, Debug, PartialEq)]
pub struct GazeLossConfig {
    /// Weight of the camera-mass cross-entropy between `w` and the per-view mass of `g_hat`
    /// (0 = the paper-literal loss).
    #[config(default = 1.0)]
    pub camera_mass_weight: f32,
}

impl GazeLossConfig {
    /// The loss described by the experiment's `[gaze]` section.
    pub fn from_core(gaze: &GazeConfig) -> Self {
        GazeLossConfig::new().with_camera_mass_weight(gaze.camera_mass_weight)
    }

    /// Builds the loss.
    ///
    /// # Errors
    /// [`GazeError::Config`] when `camera_mass_weight` is negative or not finite.
    pub fn init(&self) -> Result<GazeLoss> {
        if !(self.camera_mass_weight >= 0.0 && self.camera_mass_weight.is_finite()) {
            return Err(GazeError::config(
                "camera_mass_weight",
                format!("{} must be a finite number >= 0", self.camera_mass_weight),
            ));
        }
        Ok(GazeLoss {
            camera_mass_weight: self.camera_mass_weight,
        })
    }
}

/// The inputs of [`GazeLoss::forward`].
#[derive(Debug, Clone)]
pub struct GazeLossInput {
    /// Raw patch logits of the gaze head, `[batch, views * 256]`.
    pub logits: Tensor<2>,
    /// Patch indices of the sampled candidates, `[batch, views, k, block * block]`.
    pub candidates: Tensor<4, Int>,
    /// Within-view targets `q_{t,v,k}`, `[batch, views, k]`, each `[b, v, :]` a distribution.
    pub q: Tensor<3>,
    /// Camera weights `w_{t,v}`, `[batch, views]`, each row a distribution.
    pub w: Tensor<2>,
    /// Which cameras are present, `[batch, views]`; `None` = all. Missing views get no mass in
    /// the camera term and their `w` is treated as 0 in both terms.
    pub valid_views: Option<Tensor<2, Bool>>,
}

impl GazeLossInput {
    /// Inputs from the head's logits and the host-side samples and targets (uploaded to the
    /// logits' device).
    ///
    /// # Errors
    /// [`GazeError::Shape`] when the samples and targets disagree on batch, views or K.
    pub fn new(
        logits: Tensor<2>,
        candidates: &SampledCandidates,
        targets: &GazeTargets,
    ) -> Result<Self> {
        let c = [candidates.batch(), candidates.views(), candidates.k()];
        let t = [targets.batch(), targets.views(), targets.k()];
        if c != t {
            return Err(GazeError::shape(
                "targets",
                format!("{c:?} like the sampled candidates"),
                t,
            ));
        }
        let device = logits.device();
        Ok(GazeLossInput {
            logits,
            candidates: candidates.patch_indices(&device),
            q: targets.q(&device),
            w: targets.w(&device),
            valid_views: None,
        })
    }

    /// The same inputs with a validity mask `[batch, views]`.
    pub fn with_valid_views(mut self, valid_views: Tensor<2, Bool>) -> Self {
        self.valid_views = Some(valid_views);
        self
    }
}

/// The outputs of [`GazeLoss::forward`]; scalars are `[1]` tensors.
#[derive(Debug, Clone)]
pub struct GazeLossOutput {
    /// The loss to minimize: `candidate_term + camera_mass_weight * camera_term`, batch mean, `[1]`.
    pub loss: Tensor<1>,
    /// The paper's term `- sum_v w_v sum_k q_{v,k} log q_hat_{v,k}`, batch mean, `[1]`.
    pub candidate_term: Tensor<1>,
    /// The camera-mass cross-entropy `- sum_v w_v log m_v`, unweighted, batch mean, `[1]`
    /// (detached from the graph when `camera_mass_weight = 0`: logged, not trained on).
    pub camera_term: Tensor<1>,
    /// The loss of every frame, `[batch]`.
    pub per_sample: Tensor<1>,
    /// `q_hat_{t,v,k}`, `[batch, views, k]`.
    pub q_hat: Tensor<3>,
}

/// The gaze loss (see the module docs). Built by [`GazeLossConfig::init`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GazeLoss {
    camera_mass_weight: f32,
}

impl GazeLoss {
    /// The weight of the camera-mass term.
    pub fn camera_mass_weight(&self) -> f32 {
        self.camera_mass_weight
    }

    /// Computes the loss.
    ///
    /// # Shapes
    /// - `input.logits`: `[batch, views * 256]`
    /// - `input.candidates`: `[batch, views, k, block * block]`
    /// - `input.q`: `[batch, views, k]`; `input.w`: `[batch, views]`
    /// - `input.valid_views`: `[batch, views]`, optional
    /// - output: scalars `[1]`, `per_sample` `[batch]`, `q_hat` `[batch, views, k]`
    ///
    /// # Errors
    /// [`GazeError::Shape`] when the inputs disagree.
    pub fn forward(&self, input: GazeLossInput) -> Result<GazeLossOutput> {
        let GazeLossInput {
            logits,
            candidates,
            q,
            w,
            valid_views,
        } = input;
        let [b, n] = logits.dims();
        let views = views_of("logits", [b, n])?;
        let [_, _, k, _] = candidates.dims();
        if q.dims() != [b, views, k] {
            return Err(GazeError::shape(
                "q",
                format!("[{b}, {views}, {k}]"),
                q.dims(),
            ));
        }
        if w.dims() != [b, views] {
            return Err(GazeError::shape("w", format!("[{b}, {views}]"), w.dims()));
        }
        let valid = match &valid_views {
            Some(valid) => {
                check_valid([b, n], valid)?;
                Some(valid.clone())
            }
            None => None,
        };
        // w_{t,v}, zero on missing views.
        let w = match &valid {
            Some(valid) => w * valid.clone().float(),
            None => w,
        };

        // q_hat_{t,v,k} = softmax_k lse(block_{v,k}); candidate term per frame.
        let scores = candidate_scores(logits.clone(), candidates)?; // [b, v, k]
        let log_q_hat = log_softmax(scores, 2);
        let q_hat = log_q_hat.clone().exp();
        let candidate = (q * log_q_hat)
            .sum_dim(2)
            .squeeze_dim::<2>(2)
            .mul(w.clone())
            .sum_dim(1)
            .neg()
            .reshape([b]);

        // log m_{t,v} = log_softmax_v lse(view v), missing views masked out; camera term per frame.
        let camera_logits = if self.camera_mass_weight == 0.0 {
            logits.detach()
        } else {
            logits
        };
        let view_lse =
            logsumexp(camera_logits.reshape([b, views, PATCHES_PER_VIEW]), 2).squeeze_dim::<2>(2);
        let view_lse = match valid {
            Some(valid) => view_lse.mask_fill(valid.bool_not(), -1.0e30),
            None => view_lse,
        };
        let log_mass = log_softmax(view_lse, 1);
        let camera = (w * log_mass).sum_dim(1).neg().reshape([b]);

        let per_sample = if self.camera_mass_weight == 0.0 {
            candidate.clone()
        } else {
            candidate.clone() + camera.clone().mul_scalar(self.camera_mass_weight)
        };
        Ok(GazeLossOutput {
            loss: per_sample.clone().mean(),
            candidate_term: candidate.mean(),
            camera_term: camera.mean(),
            per_sample,
            q_hat,
        })
    }
}
