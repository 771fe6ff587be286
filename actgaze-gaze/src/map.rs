//! Patch maps on tensors: the gaze map `g_hat` (the softmax of the patch logits jointly over all
//! views and patches, missing views at zero mass), the joint renormalization of a non-negative map
//! over the valid patches of all views (the tensor twin of `actgaze_core::relevance_norm::normalize_joint`),
//! and the per-view mass of a map.
//!
//! Every map is `[batch, views * 256]`, view-major (index `v * 256 + row * 16 + col`); validity
//! masks are `[batch, views]` (`true` = the camera is present).

use actgaze_core::PATCHES_PER_VIEW;
use burn::tensor::activation::softmax;
use burn::tensor::{Bool, Tensor};

use crate::error::{GazeError, Result};

/// The logit given to patches of missing views before the softmax: finite, so that a row with no
/// valid view cannot produce NaN, and low enough that `exp` of it is exactly 0 in f32.
const MASKED_LOGIT: f32 = -1.0e30;

/// Splits `patches = views * 256`, or fails naming `what`.
pub(crate) fn views_of(what: &'static str, dims: [usize; 2]) -> Result<usize> {
    let [_, n] = dims;
    if n == 0 || !n.is_multiple_of(PATCHES_PER_VIEW) {
        return Err(GazeError::shape(what, "[batch, views * 256]", dims));
    }
    Ok(n / PATCHES_PER_VIEW)
}

/// Checks that a validity mask is `[batch, views]` for a map of `map_dims`.
pub(crate) fn check_valid(map_dims: [usize; 2], valid_views: &Tensor<2, Bool>) -> Result<()> {
    let views = views_of("patch map", map_dims)?;
    let expected = [map_dims[0], views];
    if valid_views.dims() != expected {
        return Err(GazeError::shape(
            "valid_views",
            format!("{expected:?} ([batch, views])"),
            valid_views.dims(),
        ));
    }
    Ok(())
}

/// Expands a per-view validity mask to the patches of each view.
///
/// # Shapes
/// - `valid_views`: `[batch, views]`
/// - output: `[batch, views * 256]`, `out[b, v * 256 + p] = valid_views[b, v]`
pub fn patch_validity(valid_views: Tensor<2, Bool>) -> Tensor<2, Bool> {
    let [b, v] = valid_views.dims();
    valid_views
        .unsqueeze_dim::<3>(2)
        .expand([b, v, PATCHES_PER_VIEW])
        .reshape([b, v * PATCHES_PER_VIEW])
}

/// The gaze map `g_hat = softmax(logits)` jointly over all views and patches. With a validity
/// mask, patches of missing views get exactly zero mass and the valid patches sum to 1 (a sample
/// with no valid view gets an all-zero row). Differentiable w.r.t. `logits`.
///
/// # Shapes
/// - `logits`: `[batch, views * 256]`
/// - `valid_views`: `[batch, views]`, optional
/// - output: `[batch, views * 256]`, each row sums to 1 over its valid patches
///
/// # Errors
/// [`GazeError::Shape`] when `logits` is not `[batch, views * 256]` or the mask does not match.
pub fn gaze_map(logits: Tensor<2>, valid_views: Option<Tensor<2, Bool>>) -> Result<Tensor<2>> {
    views_of("logits", logits.dims())?;
    match valid_views {
        None => Ok(softmax(logits, 1)),
        Some(valid) => {
            check_valid(logits.dims(), &valid)?;
            let mask = patch_validity(valid);
            let masked = logits.mask_fill(mask.clone().bool_not(), MASKED_LOGIT);
            Ok(softmax(masked, 1) * mask.float())
        }
    }
}

/// Joint normalization of a map over the valid patches of all views, the tensor twin of
/// `actgaze_core::relevance_norm::normalize_joint`: negative and non-finite entries count as 0,
/// missing views get zero mass, the rest is divided by its sum; a row with no mass on its valid
/// patches becomes uniform over them. Used on `alpha` and `g_hat` before the Stage III alignment
/// term. Differentiable where the row sum is positive.
///
/// # Shapes
/// - `map`: `[batch, views * 256]`
/// - `valid_views`: `[batch, views]`, optional (all views valid when absent)
/// - output: `[batch, views * 256]`, non-negative, each row sums to 1 (0 on missing views)
///
/// # Errors
/// [`GazeError::Shape`] when `map` is not `[batch, views * 256]` or the mask does not match.
pub fn normalize_joint(map: Tensor<2>, valid_views: Option<Tensor<2, Bool>>) -> Result<Tensor<2>> {
    let [b, n] = map.dims();
    views_of("map", [b, n])?;
    let device = map.device();
    let valid = match valid_views {
        Some(valid) => {
            check_valid([b, n], &valid)?;
            patch_validity(valid).float()
        }
        None => Tensor::<2>::ones([b, n], &device),
    };
    let finite = map.clone().is_finite();
    let clean = map
        .mask_fill(finite.bool_not(), 0.0)
        .clamp_min(0.0)
        .mul(valid.clone());
    let sum = clean.clone().sum_dim(1); // [b, 1]
    let has_mass = sum.clone().greater_elem(0.0).expand([b, n]);
    // The clamp keeps the unselected branch finite (and its gradient zero) where the sum is 0.
    let normalized = clean / sum.clamp_min(f32::MIN_POSITIVE);
    let uniform = valid.clone() / valid.sum_dim(1).clamp_min(1.0);
    Ok(uniform.mask_where(has_mass, normalized))
}

/// Per-view mass `sum_p map[b, v * 256 + p]`.
///
/// # Shapes
/// - `map`: `[batch, views * 256]`
/// - output: `[batch, views]`
///
/// # Errors
/// [`GazeError::Shape`] when `map` is not `[batch, views * 256]`.
pub fn view_mass(map: Tensor<2>) -> Result<Tensor<2>> {
    let [b, n] = map.dims();
    let v = views_of("map", [b, n])?;
    Ok(map
        .reshape([b, v, PATCHES_PER_VIEW])
        .sum_dim(2)
        .squeeze_dim::<2>(2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use actgaze_core::relevance_norm as core;
    use actgaze_vision::to_vec;
    use burn::tensor::{Device, TensorData};

    fn tensor2(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    fn mask(values: Vec<bool>, shape: [usize; 2], device: &Device) -> Tensor<2, Bool> {
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    fn logits(batch: usize, views: usize, scale: f32) -> Vec<f32> {
        (0..batch * views * PATCHES_PER_VIEW)
            .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * scale)
            .collect()
    }

    #[test]
    fn gaze_map_equals_the_core_softmax_row_by_row() {
        let device = Device::flex();
        let (b, v) = (2, 3);
        let n = v * PATCHES_PER_VIEW;
        let host = logits(b, v, 40.0);
        let g = to_vec(gaze_map(tensor2(host.clone(), [b, n], &device), None).expect("shape"));
        for (row, reference) in g.chunks(n).zip(host.chunks(n).map(core::softmax)) {
            let err = row
                .iter()
                .zip(&reference)
                .map(|(a, r)| (a - r).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-6, "max abs error {err}");
        }
    }

    #[test]
    fn missing_views_get_zero_mass_and_the_rest_is_the_softmax_over_valid_patches() {
        let device = Device::flex();
        let (b, v) = (2, 3);
        let n = v * PATCHES_PER_VIEW;
        let host = logits(b, v, 10.0);
        let valid = vec![true, false, true, false, false, true];
        let g = gaze_map(
            tensor2(host.clone(), [b, n], &device),
            Some(mask(valid.clone(), [b, v], &device)),
        )
        .expect("shape");
        let mass = to_vec(view_mass(g.clone()).expect("shape"));
        let g = to_vec(g);
        for s in 0..b {
            for view in 0..v {
                let m = mass[s * v + view];
                if valid[s * v + view] {
                    assert!(m > 0.0);
                } else {
                    assert_eq!(m, 0.0, "sample {s} view {view}");
                }
            }
            let total: f32 = mass[s * v..(s + 1) * v].iter().sum();
            assert!((total - 1.0).abs() < 1e-5, "{total}");
            // Valid patches follow the softmax restricted to the valid views.
            let row = &host[s * n..(s + 1) * n];
            let kept: Vec<f32> = row
                .chunks(PATCHES_PER_VIEW)
                .zip(&valid[s * v..(s + 1) * v])
                .filter(|(_, ok)| **ok)
                .flat_map(|(c, _)| c.iter().copied())
                .collect();
            let reference = core::softmax(&kept);
            let got: Vec<f32> = g[s * n..(s + 1) * n]
                .chunks(PATCHES_PER_VIEW)
                .zip(&valid[s * v..(s + 1) * v])
                .filter(|(_, ok)| **ok)
                .flat_map(|(c, _)| c.iter().copied())
                .collect();
            for (a, r) in got.iter().zip(&reference) {
                assert!((a - r).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn normalize_joint_agrees_with_core_including_the_uniform_fallback() {
        let device = Device::flex();
        let (b, v) = (3, 2);
        let n = v * PATCHES_PER_VIEW;
        let mut host: Vec<f32> = logits(b, v, 2.0); // half negative
        host[5] = f32::NAN;
        host[7] = f32::INFINITY;
        // Sample 2: all mass on its missing view -> uniform over the valid view.
        for p in 0..n {
            host[2 * n + p] = if p < PATCHES_PER_VIEW { 1.0 } else { -1.0 };
        }
        let valid = vec![true, true, false, true, false, true];
        let got = to_vec(
            normalize_joint(
                tensor2(host.clone(), [b, n], &device),
                Some(mask(valid.clone(), [b, v], &device)),
            )
            .expect("shape"),
        );
        for s in 0..b {
            let reference =
                core::normalize_joint(&host[s * n..(s + 1) * n], &valid[s * v..(s + 1) * v])
                    .expect("valid shape");
            for (a, r) in got[s * n..(s + 1) * n].iter().zip(&reference) {
                assert!((a - r).abs() < 1e-6, "sample {s}: {a} vs {r}");
            }
        }
        assert!((got[2 * n + PATCHES_PER_VIEW] - 1.0 / 256.0).abs() < 1e-7);
    }

    #[test]
    fn bad_shapes_are_rejected() {
        let device = Device::flex();
        let x = Tensor::<2>::zeros([2, 300], &device);
        assert!(matches!(
            gaze_map(x, None),
            Err(GazeError::Shape { what: "logits", .. })
        ));
        let x = Tensor::<2>::zeros([2, 512], &device);
        let bad = mask(vec![true; 6], [2, 3], &device);
        assert!(matches!(
            gaze_map(x, Some(bad)),
            Err(GazeError::Shape {
                what: "valid_views",
                ..
            })
        ));
    }
}
