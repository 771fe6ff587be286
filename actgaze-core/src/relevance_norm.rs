//! Normalizations of ActGaze: relevance responses `r_t(S)` (eq. 2) to distributions (`q_{t,v}`
//! within a candidate set, camera weights `w_{t,v}` over views: the normalization the text
//! around eq. 3 describes, the targets of the gaze loss), joint normalization of a patch map
//! over the valid patches of all views, and log-sum-exp candidate aggregation.

use crate::candidates::Candidate;
use crate::error::{CoreError, Result};
use crate::grid::PATCHES_PER_VIEW;

/// How relevance responses become a distribution.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RelevanceNorm {
    /// `relu(r) / sum(relu(r))`, uniform when the sum is below `tolerance` (the default).
    Relu {
        /// Sums below this count as "no response": the distribution is uniform.
        tolerance: f32,
    },
    /// `softmax(r / temperature)`.
    Softmax {
        /// Temperature, > 0.
        temperature: f32,
    },
}

impl Default for RelevanceNorm {
    fn default() -> Self {
        RelevanceNorm::Relu { tolerance: 1e-8 }
    }
}

/// Normalizes relevance responses `r` into a distribution (non-negative, sums to 1).
///
/// Used both for `q_{t,v}` over the K candidates of a view and for the camera weights `w_{t,v}`
/// over views. Non-finite responses are treated as 0 (no evidence), so the result is always a
/// valid distribution.
pub fn relevance_to_distribution(r: &[f32], norm: RelevanceNorm) -> Vec<f32> {
    let n = r.len();
    if n == 0 {
        return Vec::new();
    }
    let finite = |v: f32| if v.is_finite() { v } else { 0.0 };
    match norm {
        RelevanceNorm::Relu { tolerance } => {
            let pos: Vec<f64> = r.iter().map(|&v| finite(v).max(0.0) as f64).collect();
            let sum: f64 = pos.iter().sum();
            if sum < tolerance.max(0.0) as f64 || sum == 0.0 {
                vec![1.0 / n as f32; n]
            } else {
                pos.iter().map(|&v| (v / sum) as f32).collect()
            }
        }
        RelevanceNorm::Softmax { temperature } => {
            let t = if temperature > 0.0 { temperature } else { 1.0 };
            let logits: Vec<f32> = r.iter().map(|&v| finite(v) / t).collect();
            softmax(&logits)
        }
    }
}

/// Camera weights `w_{t,v}` from the camera-level responses `r_t(view v)`; sums to 1.
pub fn camera_weights(r_views: &[f32], norm: RelevanceNorm) -> Vec<f32> {
    relevance_to_distribution(r_views, norm)
}

/// Numerically stable softmax (max-subtracted, accumulated in f64).
pub fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() {
        return vec![1.0 / logits.len().max(1) as f32; logits.len()];
    }
    let exps: Vec<f64> = logits.iter().map(|&l| ((l - max) as f64).exp()).collect();
    let sum: f64 = exps.iter().sum();
    exps.iter().map(|&e| (e / sum) as f32).collect()
}

/// Joint normalization of a non-negative patch map `[views * 256]` over the valid patches of all
/// views: views with `valid[v] == false` (missing cameras) get zero mass, the rest sum to 1.
/// Negative and non-finite entries count as 0. A map with no mass on valid views becomes uniform
/// over the valid patches.
///
/// # Errors
/// [`CoreError::Shape`] when `map.len() != valid.len() * 256`; [`CoreError::Config`] when no view
/// is valid.
pub fn normalize_joint(map: &[f32], valid: &[bool]) -> Result<Vec<f32>> {
    let views = valid.len();
    if map.len() != views * PATCHES_PER_VIEW {
        return Err(CoreError::shape(
            "patch map",
            views * PATCHES_PER_VIEW,
            map.len(),
        ));
    }
    let n_valid = valid.iter().filter(|&&v| v).count();
    if n_valid == 0 {
        return Err(CoreError::config(
            "valid views",
            "at least one view must be valid",
        ));
    }
    let clean = |v: f32| {
        if v.is_finite() && v > 0.0 {
            v as f64
        } else {
            0.0
        }
    };
    let sum: f64 = map
        .chunks_exact(PATCHES_PER_VIEW)
        .zip(valid)
        .filter(|(_, ok)| **ok)
        .flat_map(|(chunk, _)| chunk.iter().map(|&v| clean(v)))
        .sum();
    let uniform = 1.0 / (n_valid * PATCHES_PER_VIEW) as f32;
    Ok(map
        .chunks_exact(PATCHES_PER_VIEW)
        .zip(valid)
        .flat_map(|(chunk, &ok)| {
            chunk.iter().map(move |&v| match (ok, sum > 0.0) {
                (false, _) => 0.0,
                (true, true) => (clean(v) / sum) as f32,
                (true, false) => uniform,
            })
        })
        .collect())
}

/// Per-view mass `sum_p map[v * 256 + p]` of a `[views * 256]` map.
pub fn view_mass(map: &[f32]) -> Vec<f32> {
    map.chunks_exact(PATCHES_PER_VIEW)
        .map(|c| c.iter().sum())
        .collect()
}

/// The candidate score of the gaze head: `log sum_{p in block} exp(logit_p)` over the patches of
/// `candidate` in one view's `[256]` logits. Stable for large logits.
///
/// Because the map is a softmax of the logits, `lse(block) - lse(all)` is the log of the block's
/// summed patch probabilities, so a softmax over candidate scores compares block masses.
pub fn candidate_logsumexp(view_logits: &[f32], candidate: &Candidate) -> f32 {
    let block: Vec<f32> = candidate.patches().map(|p| view_logits[p]).collect();
    logsumexp(block.iter().copied())
}

/// `log sum exp` of an iterator, stable (max-subtracted).
pub fn logsumexp(values: impl Iterator<Item = f32> + Clone) -> f32 {
    let max = values.clone().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() {
        return max;
    }
    let sum: f64 = values.map(|v| ((v - max) as f64).exp()).sum();
    max + sum.ln() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::candidates::CandidateSet;
    use proptest::collection::vec;
    use proptest::prelude::*;

    fn is_distribution(d: &[f32]) -> bool {
        d.iter().all(|&v| v >= 0.0 && v.is_finite()) && (d.iter().sum::<f32>() - 1.0).abs() < 1e-5
    }

    #[test]
    fn relu_normalization_matches_hand_computed_values() {
        let q = relevance_to_distribution(&[0.3, -0.2, 0.1], RelevanceNorm::default());
        assert!(
            (q[0] - 0.75).abs() < 1e-6 && q[1] == 0.0 && (q[2] - 0.25).abs() < 1e-6,
            "{q:?}"
        );
    }

    #[test]
    fn no_positive_response_gives_the_uniform_fallback() {
        let q = relevance_to_distribution(&[-0.3, -0.2, 0.0, -1.0], RelevanceNorm::default());
        assert_eq!(q, vec![0.25; 4]);
    }

    #[test]
    fn softmax_temperature_sharpens() {
        let soft =
            relevance_to_distribution(&[1.0, 0.0], RelevanceNorm::Softmax { temperature: 10.0 });
        let sharp =
            relevance_to_distribution(&[1.0, 0.0], RelevanceNorm::Softmax { temperature: 0.1 });
        assert!(sharp[0] > soft[0] && sharp[0] > 0.99);
    }

    #[test]
    fn joint_normalization_rejects_bad_shapes_and_no_valid_view() {
        assert!(normalize_joint(&[1.0; 100], &[true]).is_err());
        assert!(normalize_joint(&[1.0; 512], &[false, false]).is_err());
    }

    proptest! {
        #[test]
        fn relu_distributions_are_valid(r in vec(-1.0f32..1.0, 1..70), tol in 0.0f32..0.5) {
            let q = relevance_to_distribution(&r, RelevanceNorm::Relu { tolerance: tol });
            prop_assert!(is_distribution(&q), "{:?}", q);
            let pos_sum: f32 = r.iter().map(|v| v.max(0.0)).sum();
            if pos_sum < tol {
                prop_assert!(q.iter().all(|&v| (v - 1.0 / r.len() as f32).abs() < 1e-6));
            } else {
                // Order is preserved among positive responses; negatives get nothing.
                for (qi, ri) in q.iter().zip(&r) {
                    if *ri <= 0.0 { prop_assert_eq!(*qi, 0.0); }
                }
            }
        }

        #[test]
        fn softmax_distributions_are_valid(r in vec(-50.0f32..50.0, 1..70), t in 0.01f32..10.0) {
            let q = relevance_to_distribution(&r, RelevanceNorm::Softmax { temperature: t });
            prop_assert!(is_distribution(&q));
        }

        #[test]
        fn camera_weights_sum_to_one(r in vec(-1.0f32..1.0, 1..6)) {
            prop_assert!(is_distribution(&camera_weights(&r, RelevanceNorm::default())));
        }

        #[test]
        fn missing_views_get_zero_mass(map in vec(0.0f32..1.0, 3 * 256), missing in 0usize..3) {
            let mut valid = vec![true; 3];
            valid[missing] = false;
            let g = normalize_joint(&map, &valid).expect("valid shape");
            prop_assert!(is_distribution(&g));
            prop_assert_eq!(view_mass(&g)[missing], 0.0);
        }

        #[test]
        fn candidate_aggregation_is_the_log_of_summed_patch_probabilities(
            logits in vec(-20.0f32..20.0, 256), cand in 0usize..225,
        ) {
            let set = CandidateSet::new(2, 1).expect("valid");
            let c = set.as_slice()[cand];
            let probs = softmax(&logits);
            let block_mass: f32 = c.patches().map(|p| probs[p]).sum();
            let lse_all = logsumexp(logits.iter().copied());
            let score = candidate_logsumexp(&logits, &c);
            prop_assert!(((score - lse_all) - block_mass.ln()).abs() < 1e-3,
                "{} vs {}", score - lse_all, block_mass.ln());
        }
    }
}
