//! Per-dimension normalizers for robot state and actions, fitted on dataset statistics and saved
//! with every checkpoint so that a policy always denormalizes with the statistics it trained on.

use crate::error::{CoreError, Result};

/// Which normalization a [`Normalizer`] applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormKind {
    /// `(x - mean) / std`.
    #[default]
    ZScore,
    /// The 1st and 99th percentiles map to -1 and 1 (openpi's quantile normalization).
    Quantile,
}

/// Smallest scale a dimension may have; constant dimensions use it so the inverse stays exact.
pub const MIN_SCALE: f32 = 1e-6;

/// An invertible per-dimension affine map `y = (x - offset) / scale`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalizer {
    /// The statistic the map came from.
    pub kind: NormKind,
    /// Per-dimension offset (mean, or the q01/q99 midpoint).
    pub offset: Vec<f32>,
    /// Per-dimension scale (std, or half the q01..q99 range), at least [`MIN_SCALE`].
    pub scale: Vec<f32>,
}

impl Normalizer {
    /// The identity map over `dims` dimensions.
    pub fn identity(dims: usize) -> Self {
        Normalizer {
            kind: NormKind::ZScore,
            offset: vec![0.0; dims],
            scale: vec![1.0; dims],
        }
    }

    /// Fits the normalizer on `rows` (each of length `dims`).
    ///
    /// # Errors
    /// [`CoreError::Shape`] for no rows or ragged rows, [`CoreError::NonFinite`] for NaN or Inf.
    pub fn fit<R: AsRef<[f32]>>(kind: NormKind, rows: &[R], dims: usize) -> Result<Self> {
        if rows.is_empty() {
            return Err(CoreError::shape("normalizer rows", "at least 1", 0));
        }
        let mut columns = vec![Vec::with_capacity(rows.len()); dims];
        for (i, row) in rows.iter().enumerate() {
            let row = row.as_ref();
            if row.len() != dims {
                return Err(CoreError::shape(
                    format!("normalizer row {i}"),
                    dims,
                    row.len(),
                ));
            }
            if let Some(j) = row.iter().position(|v| !v.is_finite()) {
                return Err(CoreError::NonFinite {
                    what: format!("normalizer row {i}"),
                    index: j,
                });
            }
            for (c, &v) in columns.iter_mut().zip(row) {
                c.push(v as f64);
            }
        }
        let (offset, scale) = columns
            .iter_mut()
            .map(|col| match kind {
                NormKind::ZScore => {
                    let n = col.len() as f64;
                    let mean = col.iter().sum::<f64>() / n;
                    let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
                    (mean as f32, (var.sqrt() as f32).max(MIN_SCALE))
                }
                NormKind::Quantile => {
                    col.sort_by(f64::total_cmp);
                    let (lo, hi) = (quantile(col, 0.01), quantile(col, 0.99));
                    (
                        ((lo + hi) / 2.0) as f32,
                        (((hi - lo) / 2.0) as f32).max(MIN_SCALE),
                    )
                }
            })
            .unzip();
        Ok(Normalizer {
            kind,
            offset,
            scale,
        })
    }

    /// Number of dimensions.
    pub fn dims(&self) -> usize {
        self.offset.len()
    }

    /// Normalizes a flat buffer of rows of `dims` values in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.dims().max(1);
        for (i, v) in x.iter_mut().enumerate() {
            *v = (*v - self.offset[i % d]) / self.scale[i % d];
        }
    }

    /// The exact inverse of [`Normalizer::normalize`], in place.
    pub fn denormalize(&self, y: &mut [f32]) {
        let d = self.dims().max(1);
        for (i, v) in y.iter_mut().enumerate() {
            *v = *v * self.scale[i % d] + self.offset[i % d];
        }
    }
}

/// The quantile `q` (0 to 1) of `sorted`, linearly interpolated between the two nearest
/// values (numpy's default method); 0 for no data. The quantile normalizer's and the LeRobot
/// statistics' one definition.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The state and action normalizers of a dataset, as saved beside a checkpoint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormStats {
    /// Robot state `[S]`.
    pub state: Normalizer,
    /// Action `[A]` (applied to every step of a chunk).
    pub action: Normalizer,
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::collection::vec;
    use proptest::prelude::*;

    #[test]
    fn zscore_fits_mean_and_std() {
        let n = Normalizer::fit(NormKind::ZScore, &[[1.0, 5.0], [3.0, 5.0]], 2).expect("fits");
        assert_eq!(n.offset, vec![2.0, 5.0]);
        assert_eq!(n.scale, vec![1.0, MIN_SCALE]);
    }

    #[test]
    fn quantile_maps_the_percentiles_to_minus_one_and_one() {
        let rows: Vec<[f32; 1]> = (0..=100).map(|i| [i as f32]).collect();
        let n = Normalizer::fit(NormKind::Quantile, &rows, 1).expect("fits");
        let mut x = [1.0, 99.0];
        n.normalize(&mut x);
        assert!(
            (x[0] + 1.0).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5,
            "{x:?}"
        );
    }

    #[test]
    fn fit_rejects_nan_and_ragged_rows() {
        assert!(matches!(
            Normalizer::fit(NormKind::ZScore, &[vec![1.0, f32::NAN]], 2),
            Err(CoreError::NonFinite { index: 1, .. })
        ));
        assert!(Normalizer::fit(NormKind::ZScore, &[vec![1.0]], 2).is_err());
    }

    proptest! {
        #[test]
        fn normalizers_round_trip(
            rows in vec(vec(-100.0f32..100.0, 4), 2..40),
            quant in any::<bool>(),
            x in vec(-200.0f32..200.0, 4),
        ) {
            let kind = if quant { NormKind::Quantile } else { NormKind::ZScore };
            let n = Normalizer::fit(kind, &rows, 4).expect("fits");
            let mut y = x.clone();
            n.normalize(&mut y);
            n.denormalize(&mut y);
            for (a, b) in x.iter().zip(&y) {
                prop_assert!((a - b).abs() <= 1e-3 * (1.0 + a.abs()), "{a} vs {b}");
            }
            let json = serde_json::to_string(&n).expect("serializes");
            let back: Normalizer = serde_json::from_str(&json).expect("parses");
            prop_assert_eq!(back, n);
        }
    }
}
