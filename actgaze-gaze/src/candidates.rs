//! Candidate aggregation of the gaze head: the candidate score of a block is the log-sum-exp of
//! its patch logits, and `q_hat_{t,v}` is the softmax of the scores over the K candidates sampled
//! for view v.
//!
//! Because `g_hat` is a softmax of the logits, `score(block) - logsumexp(all logits)` is the log
//! of the block's summed patch probabilities, so `q_hat_{t,v,k}` compares the masses `g_hat`
//! gives the K sampled blocks of a view. The scores are computed with a gather of the sampled
//! blocks' patches, so the loss touches (and gradients reach) only those patches.

use actgaze_core::{CandidateSet, PATCHES_PER_VIEW};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::{GazeError, Result};
use crate::map::views_of;

/// The K candidate blocks sampled for every view of every frame of a batch, resolved on the host
/// into view-major patch indices (`v * 256 + row * 16 + col`) for the gather.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampledCandidates {
    batch: usize,
    views: usize,
    k: usize,
    block_patches: usize,
    /// Candidate ids into the set, `[batch, views, k]` row-major.
    ids: Vec<usize>,
    /// Global patch indices, `[batch, views, k, block_patches]` row-major.
    patches: Vec<i64>,
}

impl SampledCandidates {
    /// Resolves `sampled[b][v]`, the K distinct candidate ids drawn for view `v` of frame `b`
    /// (for example by [`CandidateSet::sample`]), against `set`.
    ///
    /// # Errors
    /// [`GazeError::Shape`] when the batch is empty or ragged (every frame needs the same number
    /// of views, every view the same K >= 1); [`GazeError::Targets`] for an id outside the set or
    /// an id repeated within a view.
    pub fn new(set: &CandidateSet, sampled: &[Vec<Vec<usize>>]) -> Result<Self> {
        let batch = sampled.len();
        let views = sampled.first().map_or(0, Vec::len);
        let k = sampled.first().and_then(|f| f.first()).map_or(0, Vec::len);
        if batch == 0 || views == 0 || k == 0 {
            return Err(GazeError::shape(
                "sampled candidates",
                "[batch >= 1][views >= 1][k >= 1]",
                [batch, views, k],
            ));
        }
        let block_patches = set.block() * set.block();
        let mut ids = Vec::with_capacity(batch * views * k);
        let mut patches = Vec::with_capacity(batch * views * k * block_patches);
        for (b, frame) in sampled.iter().enumerate() {
            if frame.len() != views {
                return Err(GazeError::shape(
                    "sampled candidates",
                    format!("{views} views in every frame"),
                    format!("{} views in frame {b}", frame.len()),
                ));
            }
            for (v, view) in frame.iter().enumerate() {
                if view.len() != k {
                    return Err(GazeError::shape(
                        "sampled candidates",
                        format!("K = {k} in every view"),
                        format!("{} in frame {b} view {v}", view.len()),
                    ));
                }
                for (j, &id) in view.iter().enumerate() {
                    let cand = set.get(id).ok_or_else(|| {
                        GazeError::targets(
                            "sampled candidates",
                            format!(
                                "id {id} in frame {b} view {v} is outside the set of {}",
                                set.len()
                            ),
                        )
                    })?;
                    if view[..j].contains(&id) {
                        return Err(GazeError::targets(
                            "sampled candidates",
                            format!("id {id} repeated in frame {b} view {v}"),
                        ));
                    }
                    ids.push(id);
                    patches.extend(cand.patches().map(|p| (v * PATCHES_PER_VIEW + p) as i64));
                }
            }
        }
        Ok(SampledCandidates {
            batch,
            views,
            k,
            block_patches,
            ids,
            patches,
        })
    }

    /// Frames in the batch.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Views per frame.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Candidates sampled per view (K).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Patches per candidate block (`block * block`).
    pub fn block_patches(&self) -> usize {
        self.block_patches
    }

    /// The candidate id sampled as the `k`-th candidate of `view` in `frame`.
    ///
    /// # Panics
    /// When an index is out of range.
    pub fn id(&self, frame: usize, view: usize, k: usize) -> usize {
        assert!(
            frame < self.batch && view < self.views && k < self.k,
            "index out of range"
        );
        self.ids[(frame * self.views + view) * self.k + k]
    }

    /// The view-major patch indices of every sampled block, row-major
    /// `[batch, views, k, block_patches]` (host copy of [`SampledCandidates::patch_indices`]).
    pub fn patch_indices_host(&self) -> &[i64] {
        &self.patches
    }

    /// The patch indices as an Int tensor on `device`, ready for [`candidate_scores`].
    ///
    /// # Shapes
    /// - output: `[batch, views, k, block * block]`, values in `0..views * 256`
    pub fn patch_indices(&self, device: &Device) -> Tensor<4, Int> {
        Tensor::from_data(
            TensorData::new(
                self.patches.clone(),
                [self.batch, self.views, self.k, self.block_patches],
            ),
            device,
        )
    }
}

/// Stable log-sum-exp over `dim` (kept as size 1). The subtracted maximum is detached: the
/// gradient of `m + log sum exp(x - m)` is the softmax of `x` whatever `m` is.
pub(crate) fn logsumexp<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let max = x.clone().max_dim(dim).detach();
    (x - max.clone()).exp().sum_dim(dim).log() + max
}

/// Candidate scores `s_{t,v,k} = log sum_{p in block(v, k)} exp(logit_p)`, the tensor twin of
/// `actgaze_core::relevance_norm::candidate_logsumexp`.
///
/// # Shapes
/// - `logits`: `[batch, views * 256]` (raw, unmasked)
/// - `patch_indices`: `[batch, views, k, block * block]` (from [`SampledCandidates::patch_indices`])
/// - output: `[batch, views, k]`
///
/// # Errors
/// [`GazeError::Shape`] when the batch or view count differ.
pub fn candidate_scores(logits: Tensor<2>, patch_indices: Tensor<4, Int>) -> Result<Tensor<3>> {
    let [b, n] = logits.dims();
    let views = views_of("logits", [b, n])?;
    let [bi, v, k, bb] = patch_indices.dims();
    if bi != b || v != views || k == 0 || bb == 0 {
        return Err(GazeError::shape(
            "patch_indices",
            format!("[{b}, {views}, k >= 1, block * block]"),
            patch_indices.dims(),
        ));
    }
    let flat = patch_indices.reshape([b, v * k * bb]);
    let gathered = logits.gather(1, flat).reshape([b, v, k, bb]);
    Ok(logsumexp(gathered, 3).squeeze_dim::<3>(3))
}

/// `q_hat_{t,v}`: the softmax of the candidate scores over the K sampled candidates of each view.
///
/// # Shapes
/// - `scores`: `[batch, views, k]`
/// - output: `[batch, views, k]`, each `[b, v, :]` sums to 1
pub fn candidate_distribution(scores: Tensor<3>) -> Tensor<3> {
    softmax(scores, 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use actgaze_core::relevance_norm::candidate_logsumexp;

    #[test]
    fn indices_are_view_major_and_follow_the_candidate_blocks() {
        let set = CandidateSet::new(2, 2).expect("valid");
        let s = SampledCandidates::new(&set, &[vec![vec![0, 9], vec![63, 1]]]).expect("valid");
        assert_eq!(
            (s.batch(), s.views(), s.k(), s.block_patches()),
            (1, 2, 2, 4)
        );
        let idx = s.patch_indices_host();
        assert_eq!(&idx[0..4], &[0, 1, 16, 17]);
        // candidate 9 = row 2, col 2 (stride 2): patches 34, 35, 50, 51
        assert_eq!(&idx[4..8], &[34, 35, 50, 51]);
        // view 1, candidate 63 = row 14, col 14: 256 + 238, 239, 254, 255
        assert_eq!(&idx[8..12], &[494, 495, 510, 511]);
        assert_eq!(s.id(0, 1, 0), 63);
    }

    #[test]
    fn scores_equal_the_core_candidate_logsumexp() {
        let device = Device::flex();
        let set = CandidateSet::new(2, 1).expect("valid");
        let (b, v) = (2, 3);
        let host: Vec<f32> = (0..b * v * 256)
            .map(|i| ((i * 104729 % 997) as f32 / 997.0 - 0.5) * 60.0)
            .collect();
        let sampled: Vec<Vec<Vec<usize>>> = (0..b)
            .map(|f| {
                (0..v)
                    .map(|view| vec![(f * 31 + view * 7) % 223 + 1, 224, 0])
                    .collect()
            })
            .collect();
        let s = SampledCandidates::new(&set, &sampled).expect("valid");
        let logits = Tensor::<2>::from_data(TensorData::new(host.clone(), [b, v * 256]), &device);
        let scores: Vec<f32> = candidate_scores(logits, s.patch_indices(&device))
            .expect("shapes")
            .try_into_vec_as::<f32>()
            .expect("f32");
        for f in 0..b {
            for view in 0..v {
                let row = &host[(f * v + view) * 256..(f * v + view + 1) * 256];
                for k in 0..3 {
                    let cand = set.as_slice()[s.id(f, view, k)];
                    let reference = candidate_logsumexp(row, &cand);
                    let got = scores[(f * v + view) * 3 + k];
                    assert!((got - reference).abs() < 1e-4, "{got} vs {reference}");
                }
            }
        }
    }

    #[test]
    fn ragged_repeated_and_out_of_range_samples_are_rejected() {
        let set = CandidateSet::new(2, 2).expect("valid");
        assert!(matches!(
            SampledCandidates::new(&set, &[vec![vec![0, 1]], vec![vec![0]]]),
            Err(GazeError::Shape { .. })
        ));
        assert!(matches!(
            SampledCandidates::new(&set, &[vec![vec![3, 3]]]),
            Err(GazeError::Targets { .. })
        ));
        let err = SampledCandidates::new(&set, &[vec![vec![64]]]).expect_err("64 candidates");
        assert!(err.to_string().contains("64"), "{err}");
        assert!(SampledCandidates::new(&set, &[]).is_err());
    }
}
