//! The gaze-guided attention alignment term of Stage III (eq. 4 of the paper):
//! `||alpha_{theta,t} - g_hat_t||_2^2`, both maps normalized over the valid patches of all views
//! (use [`crate::normalize_joint`] first where they are not).

use crate::error::{GazeError, Result};
use crate::map::views_of;
use burn::tensor::Tensor;

/// `||alpha - g_hat||^2` summed over patches, per frame. The gradient flows into both arguments:
/// Stage III passes a `g_hat` from the frozen head (detached, or from `head.valid()`), so only
/// the policy's attention `alpha` is trained.
///
/// # Shapes
/// - `alpha`: `[batch, views * 256]`, the action expert's attention over vision tokens
/// - `g_hat`: `[batch, views * 256]`, the gaze map
/// - output: `[batch]`; take `.mean()` for the batch loss
///
/// # Errors
/// [`GazeError::Shape`] when the shapes differ or are not `[batch, views * 256]`.
pub fn alignment_loss(alpha: Tensor<2>, g_hat: Tensor<2>) -> Result<Tensor<1>> {
    views_of("alpha", alpha.dims())?;
    if g_hat.dims() != alpha.dims() {
        return Err(GazeError::shape(
            "g_hat",
            format!("{:?} like alpha", alpha.dims()),
            g_hat.dims(),
        ));
    }
    let [b, _] = alpha.dims();
    Ok((alpha - g_hat).square().sum_dim(1).reshape([b]))
}
