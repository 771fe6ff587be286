//! Softmax and attention for training and for inference.
//!
//! Under autodiff, burn 0.22 has no softmax or attention backward of its own: `softmax` and the
//! fused `attention` fall back to primitive ops (max, sub, exp, sum, div), whose backward
//! recomputes `exp` from the saved input (scalar libm `expf` on burn-flex) and takes several
//! full passes for the division. On the quick preset's Stage I step that exp alone was 13% of
//! the CPU time (`bench/perf_ops.py`). [`softmax`] here computes the value with the backend's
//! fused, vectorized softmax on the detached scores, `P0 = softmax(detach(S))`, and attaches the
//! exact softmax gradient through a term that is zero in value:
//!
//! `P = P0 + P0 * (D - detach(D))`, with `D = S - sum_j(P0_j * S_j)` and `P0` a constant,
//!
//! so `P == P0` and `dP_i/dS_j = P0_i * (delta_ij - P0_j)`, the softmax Jacobian. Its backward
//! is a few multiplies and one reduction, with no `exp` and no division. Scores must be finite
//! (use a large negative bias, not `-inf`, for masked keys: `inf - inf` is NaN). Without
//! autodiff both functions are the fused kernels.

use burn::tensor::activation;
use burn::tensor::module;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Tensor};

use crate::fused::Kernels;

/// Softmax over `dim`: the fused kernel ([`crate::fused::softmax`]) on burn-flex with
/// [`Kernels::Fused`], otherwise [`softmax_decomposed`].
pub fn softmax<const D: usize>(scores: Tensor<D>, dim: usize, kernels: Kernels) -> Tensor<D> {
    crate::fused::softmax(scores, dim, kernels)
}

/// Softmax over `dim` from burn's ops with a cheap backward (see the module docs); the
/// backend's softmax when `scores` is not on an autodiff device.
pub fn softmax_decomposed<const D: usize>(scores: Tensor<D>, dim: usize) -> Tensor<D> {
    if !scores.is_autodiff() {
        return activation::softmax(scores, dim);
    }
    // On the inner backend: its fused softmax (the autodiff backend's is primitive ops).
    let p0 = activation::softmax(scores.clone().without_autodiff(), dim).autodiff();
    let centre = (p0.clone() * scores.clone()).sum_dim(dim);
    let d = scores - centre;
    let zero = d.clone() - d.detach();
    p0.clone() + p0 * zero
}

/// Scaled dot-product attention `softmax(q k^T / sqrt(d_k)) v` over `[batch, heads, n, d_k]`.
///
/// Without autodiff: burn's fused [`module::attention`] (no probabilities materialized). Under
/// autodiff on burn-flex with [`Kernels::Fused`]: one fused op with its own backward
/// (`crate::fused`). Otherwise the explicit product with [`softmax_decomposed`], the query
/// scaled before the product (a `d_k`-wide tensor instead of the `n`-wide scores).
/// `key_padding` marks keys no query may attend to.
///
/// # Shapes
/// - `q`, `k`, `v`: `[batch, heads, n, d_k]`
/// - `key_padding`: `[batch, n]`
/// - output: `[batch, heads, n, d_k]`
pub fn attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    key_padding: Option<Tensor<2, Bool>>,
    kernels: Kernels,
) -> Tensor<4> {
    if crate::fused::attention_applies(&q.device(), kernels) {
        crate::fused::attention(q, k, v, key_padding)
    } else {
        attention_decomposed(q, k, v, key_padding)
    }
}

/// Multi-head attention of a packed projection: `qkv` is `[batch, n, 3 * d]`, laid out as
/// `[batch, n, 3, heads, d / heads]` (queries, keys, values, each split into heads, as one
/// linear layer of width `3 d` writes them); the result is the heads' outputs side by side,
/// `[batch, n, d]`. On the fused route one op ([`crate::fused`]); otherwise
/// [`attention_packed_decomposed`].
///
/// # Panics
/// When the last dimension is not `3 * heads * d_k`.
pub fn attention_packed(
    qkv: Tensor<3>,
    heads: usize,
    key_padding: Option<Tensor<2, Bool>>,
    kernels: Kernels,
) -> Tensor<3> {
    let width = qkv.dims()[2];
    assert!(
        heads > 0 && width.is_multiple_of(3 * heads),
        "attention_packed: width {width} is not 3 * {heads} heads * d_k"
    );
    if crate::fused::attention_applies(&qkv.device(), kernels) {
        crate::fused::attention_packed(qkv, heads, key_padding)
    } else {
        attention_packed_decomposed(qkv, heads, key_padding)
    }
}

/// [`attention_packed`] from burn's ops alone: reshape, permute and slice around
/// [`attention_decomposed`].
pub fn attention_packed_decomposed(
    qkv: Tensor<3>,
    heads: usize,
    key_padding: Option<Tensor<2, Bool>>,
) -> Tensor<3> {
    let [b, n, width] = qkv.dims();
    let (h, d) = (heads, width / 3);
    let dk = d / h;
    // [b, n, 3d] -> [3, b, h, n, dk]
    let qkv = qkv.reshape([b, n, 3, h, dk]).permute([2, 0, 3, 1, 4]);
    let part = |i: usize| qkv.clone().narrow(0, i, 1).reshape([b, h, n, dk]);
    let context = attention_decomposed(part(0), part(1), part(2), key_padding);
    context.swap_dims(1, 2).reshape([b, n, d])
}

/// [`attention`] from burn's ops alone: [`module::attention`] without autodiff, the explicit
/// product with [`softmax_decomposed`] under it (the fused op's reference).
pub fn attention_decomposed(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    key_padding: Option<Tensor<2, Bool>>,
) -> Tensor<4> {
    let [b, h, n, dk] = q.dims();
    if !q.is_autodiff() {
        let mask = key_padding.map(|m| m.reshape([b, 1, 1, n]).expand([b, h, n, n]));
        return module::attention(q, k, v, mask, None, AttentionModuleOptions::default());
    }
    let scores = q
        .mul_scalar(1.0 / (dk as f32).sqrt())
        .matmul(k.swap_dims(2, 3));
    let scores = match key_padding {
        Some(m) => {
            let bias = m.float().mul_scalar(MASKED_SCORE).reshape([b, 1, 1, n]);
            scores + bias
        }
        None => scores,
    };
    softmax_decomposed(scores, 3).matmul(v)
}

/// Additive score of a padding key: `exp` underflows to exactly 0 after the softmax's max shift.
pub const MASKED_SCORE: f32 = -1.0e9;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::to_vec;
    use burn::tensor::{Device, Distribution, TensorData};

    fn max_diff(a: Vec<f32>, b: Vec<f32>) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn softmax_value_and_gradient_equal_burns() {
        let device = Device::flex().autodiff();
        device.seed(1);
        let base = Tensor::<3>::random([2, 5, 7], Distribution::Normal(0.0, 3.0), &device);
        // A masked key (large negative score) in one row.
        let bias = Tensor::<3>::from_data(
            TensorData::new(
                (0..70)
                    .map(|i| if i == 3 { MASKED_SCORE } else { 0.0 })
                    .collect(),
                [2, 5, 7],
            ),
            &device,
        );
        let weights = Tensor::<3>::random([2, 5, 7], Distribution::Normal(0.0, 1.0), &device);
        for dim in [1, 2] {
            let run = |fast: bool| {
                let s = (base.clone() + bias.clone()).detach().require_grad();
                let p = if fast {
                    softmax(s.clone(), dim, Kernels::Fused)
                } else {
                    activation::softmax(s.clone(), dim)
                };
                let value = to_vec(p.clone());
                let grads = (p * weights.clone()).sum().backward();
                let g = s.grad(&grads).expect("gradient of the scores");
                (value, to_vec(g))
            };
            let (v_fast, g_fast) = run(true);
            let (v_ref, g_ref) = run(false);
            assert!(max_diff(v_fast, v_ref) < 1e-6, "dim {dim}: value");
            assert!(
                max_diff(g_fast.clone(), g_ref) < 1e-5,
                "dim {dim}: gradient"
            );
            assert!(
                g_fast.iter().any(|g| g.abs() > 1e-3),
                "a non-trivial gradient"
            );
        }
    }

    #[test]
    fn attention_under_autodiff_equals_the_fused_kernel() {
        let inference = Device::flex();
        let device = inference.clone().autodiff();
        device.seed(2);
        let [b, h, n, dk] = [2, 2, 6, 4];
        let rand = || Tensor::<4>::random([b, h, n, dk], Distribution::Normal(0.0, 1.0), &device);
        let (q, k, v) = (rand(), rand(), rand());
        let padding = Tensor::<2, Bool>::from_data(
            TensorData::new((0..b * n).map(|i| i == 4 || i == 11).collect(), [b, n]),
            &device,
        );
        for mask in [None, Some(padding)] {
            let fused = attention(
                q.clone().without_autodiff(),
                k.clone().without_autodiff(),
                v.clone().without_autodiff(),
                mask.clone().map(|m| m.without_autodiff()),
                Kernels::Fused,
            );
            let q = q.clone().detach().require_grad();
            let out = attention(
                q.clone(),
                k.clone(),
                v.clone(),
                mask.clone(),
                Kernels::Fused,
            );
            assert!(max_diff(to_vec(out.clone()), to_vec(fused)) < 1e-5);
            // The gradient equals that of burn's own (primitive-op) attention.
            let grads = out.sum().backward();
            let g = to_vec(q.grad(&grads).expect("gradient"));
            let q2 = q.clone().detach().require_grad();
            let reference = module::attention(
                q2.clone(),
                k.clone(),
                v.clone(),
                mask.map(|m| m.reshape([b, 1, 1, n]).expand([b, h, n, n])),
                None,
                AttentionModuleOptions::default(),
            );
            let grads = reference.sum().backward();
            let g_ref = to_vec(q2.grad(&grads).expect("gradient"));
            assert!(max_diff(g, g_ref) < 1e-5);
        }
    }
}
