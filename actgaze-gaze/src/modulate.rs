//! Token modulation for the ablation "without counterfactual supervision" (the paper's ablation
//! table): the gaze head is trained only through the action objective. Its map rescales the
//! vision tokens that the frozen policy's action expert reads, and the action loss is
//! backpropagated through the rescaled tokens into the head.
//!
//! The mechanism: `tokens'_{b,p,:} = tokens_{b,p,:} * N_b * g_hat_{b,p}`, where `N_b` is the
//! number of valid patches of frame b (`views * 256` without a mask). A uniform map over the
//! valid patches is therefore the identity, a map concentrated on a region amplifies its tokens
//! and suppresses the others, and the total "token mass" `sum_p N_b g_hat_{b,p}` stays `N_b`.
//! Tokens of missing views pass through unchanged (the policy's own handling of missing cameras
//! applies to them). With the head's zero-initialized output layer the ablation starts from the
//! unmodified policy.

use burn::tensor::{Bool, Tensor};

use crate::error::{GazeError, Result};
use crate::map::{check_valid, patch_validity, views_of};

/// Rescales every vision token by `N * g_hat` of its patch (see the module docs).
/// Differentiable w.r.t. `g_hat` (and so the head's parameters) and `tokens`.
///
/// # Shapes
/// - `tokens`: `[batch, views * 256, d_model]`, view-major
/// - `g_hat`: `[batch, views * 256]`, summing to 1 over the valid patches
/// - `valid_views`: `[batch, views]`, optional
/// - output: `[batch, views * 256, d_model]`
///
/// # Errors
/// [`GazeError::Shape`] when the shapes disagree.
pub fn modulate_tokens(
    tokens: Tensor<3>,
    g_hat: Tensor<2>,
    valid_views: Option<Tensor<2, Bool>>,
) -> Result<Tensor<3>> {
    let [b, n] = g_hat.dims();
    views_of("g_hat", [b, n])?;
    let [tb, tn, _] = tokens.dims();
    if [tb, tn] != [b, n] {
        return Err(GazeError::shape(
            "tokens",
            format!("[{b}, {n}, d_model] like g_hat"),
            tokens.dims(),
        ));
    }
    let scale = match valid_views {
        None => g_hat.mul_scalar(n as f32),
        Some(valid) => {
            check_valid([b, n], &valid)?;
            let valid = patch_validity(valid).float();
            let count = valid.clone().sum_dim(1); // [b, 1]
            let invalid = valid.clone().neg().add_scalar(1.0);
            g_hat * count * valid + invalid
        }
    };
    Ok(tokens * scale.unsqueeze_dim::<3>(2))
}
