//! Fused CPU kernels with hand-written backward passes, through burn's backend extension.
//!
//! Under autodiff, burn 0.22 records attention as about ten tracked ops (with the
//! `[sequences, heads, n, n]` probabilities stored for the backward), LayerNorm as about eleven,
//! and evaluates `exp`/`erf` with scalar libm calls. On burn-flex, with [`Kernels::Fused`]
//! selected (the config's top-level `kernels`: each network holds the choice as a value and
//! passes it to every op here), the four ops here are one autodiff node each, with their own
//! kernels ([`cpu`]) and backward:
//!
//! - attention ([`crate::attention::attention`]): `softmax(q k^T / sqrt(d_k) + mask) v`. The
//!   forward keeps only the output and each query row's softmax maximum and normalizer; the
//!   backward recomputes the probabilities from them (the flash-attention recipe: no
//!   probability matrix is stored between the passes). The products are burn-flex's matmuls
//!   (gemm); the row passes are fused and multi-threaded. The transformer block calls it as
//!   [`crate::attention::attention_packed`] on its `3 d`-wide projection: the head split and
//!   merge happen inside the op (no reshape, permute or slice nodes), and the batch runs in
//!   chunks of about 2 MiB of scores, so the buffers stay in cache and are reused instead of
//!   being page-faulted, zeroed and copied at full batch size (14-16 % of a Stage I step at
//!   both bench sizes, 2026-12-18).
//! - [`softmax`]: over any dimension, its backward `p (dy - sum(p dy))` in one pass.
//! - [`layer_norm`]: one pass per row forward, one backward (input, scale and shift gradients).
//! - [`gelu`]: exact GELU with a vectorizable `erf` (absolute error below `6e-7`, see
//!   [`cpu::erf_and_gauss`]).
//!
//! Any other backend (wgpu), and [`Kernels::Decomposed`], take the decomposed burn path, which
//! is also the reference the fused ops are tested against. Calling a Flex kernel on another
//! backend would panic, so every entry point checks the tensor's device first.

pub mod cpu;
mod ops;

use burn::backend::{Autodiff, DispatchDevice, Flex};
use burn::nn::LayerNorm;
use burn::tensor::{Bool, Device, Tensor};

pub use actgaze_core::config::Kernels;

/// Where a tensor's fused op runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Route {
    /// burn-flex under autodiff: the fused op with its own backward.
    FlexAutodiff,
    /// burn-flex without autodiff: the fused forward alone.
    Flex,
    /// The decomposed burn ops.
    Decomposed,
}

fn route(device: &Device, kernels: Kernels) -> Route {
    if kernels == Kernels::Decomposed {
        return Route::Decomposed;
    }
    // Gradient checkpointing would need a different autodiff type; the project never enables it.
    if device
        .gradient_checkpointing_strategy()
        .is_some_and(|s| s != burn::backend::GradientCheckpointingStrategy::Disabled)
    {
        return Route::Decomposed;
    }
    let inner = device.clone().without_autodiff();
    match (inner.as_dispatch(), device.is_autodiff()) {
        (DispatchDevice::Flex(_), true) => Route::FlexAutodiff,
        (DispatchDevice::Flex(_), false) => Route::Flex,
        _ => Route::Decomposed,
    }
}

type AdFlex = Autodiff<Flex>;

fn ad<const D: usize>(t: Tensor<D>) -> burn::backend::tensor::FloatTensor<AdFlex> {
    t.try_into_primitive::<AdFlex>()
        .expect("routed to Autodiff<Flex>: the tensor lives there")
}

fn flex<const D: usize>(t: Tensor<D>) -> burn::backend::tensor::FloatTensor<Flex> {
    t.try_into_primitive::<Flex>()
        .expect("routed to Flex: the tensor lives there")
}

/// Exact GELU, `x Phi(x)`.
pub fn gelu<const D: usize>(x: Tensor<D>, kernels: Kernels) -> Tensor<D> {
    match route(&x.device(), kernels) {
        Route::FlexAutodiff => Tensor::from_primitive::<AdFlex>(ops::gelu_autodiff(ad(x))),
        Route::Flex => Tensor::from_primitive::<Flex>(ops::gelu_flex(flex(x))),
        Route::Decomposed => burn::tensor::activation::gelu(x),
    }
}

/// LayerNorm over the last dimension with `norm`'s scale and shift, as `norm.forward(x)`.
///
/// `norm` must have its shift (`LayerNormConfig::bias`, the default) and the default epsilon
/// `1e-5` ([`LAYER_NORM_EPS`]), as every LayerNorm in the workspace does; burn does not expose
/// a module's epsilon, so a module without a shift takes burn's own path.
pub fn layer_norm<const D: usize>(norm: &LayerNorm, x: Tensor<D>, kernels: Kernels) -> Tensor<D> {
    let route = route(&x.device(), kernels);
    let Some(beta) = norm.beta.as_ref().filter(|_| route != Route::Decomposed) else {
        return norm.forward(x);
    };
    let (gamma, beta) = (norm.gamma.val(), beta.val());
    match route {
        // A module on the inference device applied to an autodiff input: its parameters are
        // constants of the op (as burn treats them).
        Route::FlexAutodiff => Tensor::from_primitive::<AdFlex>(ops::layer_norm_autodiff(
            ad(x),
            ad(lift(gamma)),
            ad(lift(beta)),
        )),
        // Parameters that need a gradient of an input that has none: burn's own op.
        Route::Flex if gamma.is_autodiff() || beta.is_autodiff() => norm.forward(x),
        Route::Flex => {
            Tensor::from_primitive::<Flex>(ops::layer_norm_flex(flex(x), flex(gamma), flex(beta)))
        }
        Route::Decomposed => norm.forward(x),
    }
}

/// The epsilon of every LayerNorm in the workspace (burn's `LayerNormConfig` default).
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// Softmax over `dim`.
pub fn softmax<const D: usize>(x: Tensor<D>, dim: usize, kernels: Kernels) -> Tensor<D> {
    match route(&x.device(), kernels) {
        Route::FlexAutodiff => {
            Tensor::from_primitive::<AdFlex>(ops::softmax_autodiff(ad(x.swap_dims(dim, D - 1))))
                .swap_dims(dim, D - 1)
        }
        Route::Flex => burn::tensor::activation::softmax(x, dim),
        Route::Decomposed => crate::attention::softmax_decomposed(x, dim),
    }
}

/// Whether [`attention`] runs for these queries (burn-flex with [`Kernels::Fused`], with or
/// without autodiff); otherwise the caller takes the decomposed path.
pub(crate) fn attention_applies(device: &Device, kernels: Kernels) -> bool {
    route(device, kernels) != Route::Decomposed
}

/// Scaled dot-product attention over `[batch, heads, n, d_k]` as one op (under autodiff, with
/// its own backward); `key_padding` `[batch, n_keys]` marks keys no query may attend to. Only
/// where [`attention_applies`].
pub(crate) fn attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    key_padding: Option<Tensor<2, Bool>>,
) -> Tensor<4> {
    let bias = key_padding.map(key_bias);
    // The caller chose the fused route; only the autodiff side is left to tell.
    if route(&q.device(), Kernels::Fused) == Route::Flex {
        return Tensor::from_primitive::<Flex>(ops::attention_flex(
            flex(q),
            flex(k),
            flex(v),
            bias,
        ));
    }
    Tensor::from_primitive::<AdFlex>(ops::attention_autodiff(
        ad(q),
        ad(lift(k)),
        ad(lift(v)),
        bias,
    ))
}

/// `t` on the autodiff device: a tensor of the inference device beside autodiff inputs is a
/// constant of the op.
/// [`crate::attention::attention_packed`] on the fused route: the head split, the attention and
/// the head merge in one op with one backward, so the graph holds no reshape, permute or slice
/// of the projection (each a copy forward and a full-size buffer backward).
pub(crate) fn attention_packed(
    qkv: Tensor<3>,
    heads: usize,
    key_padding: Option<Tensor<2, Bool>>,
) -> Tensor<3> {
    let bias = key_padding.map(key_bias);
    // As in `attention`: the caller chose the fused route.
    if route(&qkv.device(), Kernels::Fused) == Route::Flex {
        return Tensor::from_primitive::<Flex>(ops::attention_packed_flex(flex(qkv), heads, bias));
    }
    Tensor::from_primitive::<AdFlex>(ops::attention_packed_autodiff(ad(qkv), heads, bias))
}

/// The additive score bias of a key-padding mask `[batch, n]` on the host: [`MASKED_SCORE`]
/// at padding keys, 0 elsewhere.
///
/// [`MASKED_SCORE`]: crate::attention::MASKED_SCORE
fn key_bias(mask: Tensor<2, Bool>) -> Vec<f32> {
    mask.float()
        .mul_scalar(crate::attention::MASKED_SCORE)
        .without_autodiff()
        .try_into_vec_as::<f32>()
        .expect("an f32 mask")
}

fn lift<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    if t.is_autodiff() { t } else { t.autodiff() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::{MASKED_SCORE, attention_decomposed, softmax_decomposed};
    use crate::to_vec;
    use burn::nn::LayerNormConfig;
    use burn::tensor::{Distribution, TensorData};
    use proptest::prelude::*;

    /// The largest difference relative to the reference's largest magnitude (at least 1).
    fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
            / scale
    }

    fn device() -> Device {
        Device::flex().autodiff()
    }

    fn random<const D: usize>(shape: [usize; D], seed: u64, sd: f32) -> Tensor<D> {
        let device = device();
        device.seed(seed);
        Tensor::<D>::random(shape, Distribution::Normal(0.0, sd as f64), &device)
    }

    fn mask(b: usize, n: usize, bits: u64) -> Tensor<2, Bool> {
        Tensor::<2, Bool>::from_data(
            TensorData::new(
                (0..b * n).map(|i| bits >> (i % 64) & 1 == 1).collect(),
                [b, n],
            ),
            &device(),
        )
    }

    /// Output and (q, k, v) gradients of `sum(attention(q, k, v) * w)`.
    fn attention_run(
        fused: bool,
        inputs: &[Tensor<4>; 4],
        key_padding: Option<Tensor<2, Bool>>,
    ) -> [Vec<f32>; 4] {
        let [q, k, v, w] = inputs.clone().map(|t| t.detach().require_grad());
        let out = if fused {
            assert!(attention_applies(&q.device(), Kernels::Fused));
            attention(q.clone(), k.clone(), v.clone(), key_padding)
        } else {
            attention_decomposed(q.clone(), k.clone(), v.clone(), key_padding)
        };
        let value = to_vec(out.clone());
        let grads = (out * w.detach()).sum().backward();
        let g = |t: &Tensor<4>| to_vec(t.grad(&grads).expect("a gradient"));
        [value, g(&q), g(&k), g(&v)]
    }

    #[test]
    fn flex_routes_to_the_fused_kernels_and_others_do_not() {
        let fused = Kernels::Fused;
        assert_eq!(
            route(&Device::flex().autodiff(), fused),
            Route::FlexAutodiff
        );
        assert_eq!(route(&Device::flex(), fused), Route::Flex);
        let decomposed = Kernels::Decomposed;
        assert_eq!(
            route(&Device::flex().autodiff(), decomposed),
            Route::Decomposed
        );
        assert_eq!(route(&Device::flex(), decomposed), Route::Decomposed);
        assert!(matches!("fused".parse::<Kernels>(), Ok(Kernels::Fused)));
        assert!("fast".parse::<Kernels>().is_err());
    }

    /// The packed op's output and the gradient of `qkv` under the loss `sum(out * w)`, fused or
    /// from burn's ops.
    fn packed_run(
        fused: bool,
        qkv: &Tensor<3>,
        w: &Tensor<3>,
        heads: usize,
        key_padding: Option<Tensor<2, Bool>>,
    ) -> (Vec<f32>, Vec<f32>) {
        use crate::attention::{attention_packed, attention_packed_decomposed};
        let x = qkv.clone().detach().require_grad();
        let out = if fused {
            attention_packed(x.clone(), heads, key_padding, Kernels::Fused)
        } else {
            attention_packed_decomposed(x.clone(), heads, key_padding)
        };
        let value = to_vec(out.clone());
        let grads = (out * w.clone()).sum().backward();
        (value, to_vec(x.grad(&grads).expect("a gradient")))
    }

    #[test]
    fn packed_attention_over_several_batch_chunks_equals_the_decomposed_op() {
        // 520 keys: one batch element's scores are over 1 MiB, so each element is its own chunk
        // (`ops::chunk_of`), and the masks and row statistics are sliced per chunk.
        let (b, n, h, dk) = (3, 520, 1, 3);
        let qkv = random([b, n, 3 * h * dk], 7, 1.0);
        let w = random([b, n, h * dk], 8, 1.0);
        let m = Some(mask(b, n, 0x0F0F_00FF_1234_5678));
        let run = |fused| packed_run(fused, &qkv, &w, h, m.clone());
        let ((v, g), (v_ref, g_ref)) = (run(true), run(false));
        assert!(rel_diff(&v, &v_ref) < 2e-6, "output");
        assert!(rel_diff(&g, &g_ref) < 2e-5, "gradient of qkv");
        assert!(g.iter().any(|x| x.abs() > 1e-4), "a non-trivial gradient");
    }

    proptest! {
        // A fixed seed: the same cases on every run (passed with 400 cases and random seeds).
        #![proptest_config(ProptestConfig {
            cases: 48,
            rng_seed: proptest::test_runner::RngSeed::Fixed(20261216),
            ..ProptestConfig::default()
        })]

        /// Forward within 2e-6 and every input gradient within 2e-5 (relative to the largest
        /// reference magnitude) of the decomposed op, masked keys included.
        #[test]
        fn fused_attention_equals_the_decomposed_op(
            b in 1usize..4, h in 1usize..4, n in 1usize..21, dk in 1usize..10,
            masked in any::<bool>(), bits in any::<u64>(), seed in 0u64..1000,
        ) {
            let shape = [b, h, n, dk];
            let inputs = [
                random(shape, seed, 1.0),
                random(shape, seed + 1, 1.0),
                random(shape, seed + 2, 1.0),
                random(shape, seed + 3, 1.0),
            ];
            let m = masked.then(|| mask(b, n, bits));
            let fused = attention_run(true, &inputs, m.clone());
            let reference = attention_run(false, &inputs, m);
            prop_assert!(rel_diff(&fused[0], &reference[0]) < 2e-6, "output");
            for (i, name) in [(1, "q"), (2, "k"), (3, "v")] {
                let d = rel_diff(&fused[i], &reference[i]);
                prop_assert!(d < 2e-5, "gradient of {}: {}", name, d);
            }
        }

        /// Without autodiff (the inference device) the fused forward is within 2e-6 of burn's
        /// own attention, masked keys included. Every row keeps its first key: a row with every
        /// key masked is the mean of the values here (the masked score is finite) and zero in
        /// burn's, and no caller pads every key.
        #[test]
        fn fused_packed_attention_equals_the_decomposed_op(
            b in 1usize..4, h in 1usize..4, n in 1usize..21, dk in 1usize..10,
            masked in any::<bool>(), bits in any::<u64>(), seed in 0u64..1000,
        ) {
            use crate::attention::{attention_packed, attention_packed_decomposed};
            let qkv = random([b, n, 3 * h * dk], seed, 1.0);
            let w = random([b, n, h * dk], seed + 1, 1.0);
            let m = masked.then(|| mask(b, n, bits));
            let run = |fused| packed_run(fused, &qkv, &w, h, m.clone());
            let ((v, g), (v_ref, g_ref)) = (run(true), run(false));
            prop_assert!(rel_diff(&v, &v_ref) < 2e-6, "output");
            let d = rel_diff(&g, &g_ref);
            prop_assert!(d < 2e-5, "gradient of qkv: {}", d);
            // And at inference, against burn's kernel.
            let x = qkv.clone().without_autodiff();
            let first_keys = (0..b).fold(0u64, |acc, r| acc | 1 << (r * n % 64));
            let pad = masked.then(|| mask(b, n, bits & !first_keys).without_autodiff());
            let fused = to_vec(attention_packed(x.clone(), h, pad.clone(), Kernels::Fused));
            let reference = to_vec(attention_packed_decomposed(x, h, pad));
            prop_assert!(rel_diff(&fused, &reference) < 2e-6, "inference output");
        }

        #[test]
        fn fused_inference_attention_equals_burns(
            b in 1usize..4, h in 1usize..4, n in 1usize..21, dk in 1usize..10,
            masked in any::<bool>(), bits in any::<u64>(), seed in 0u64..1000,
        ) {
            let inference = |t: Tensor<4>| t.without_autodiff();
            let q = inference(random([b, h, n, dk], seed, 1.0));
            let k = inference(random([b, h, n, dk], seed + 1, 1.0));
            let v = inference(random([b, h, n, dk], seed + 2, 1.0));
            let first_keys = (0..b).fold(0u64, |acc, r| acc | 1 << (r * n % 64));
            let pad = masked.then(|| mask(b, n, bits & !first_keys).without_autodiff());
            prop_assert!(attention_applies(&q.device(), Kernels::Fused));
            let fused = to_vec(attention(q.clone(), k.clone(), v.clone(), pad.clone()));
            let reference = to_vec(attention_decomposed(q, k, v, pad));
            let d = rel_diff(&fused, &reference);
            prop_assert!(d < 2e-6, "output: {}", d);
        }

        /// Value within 1e-6 and gradient within 1e-5 of the decomposed softmax, over every dim.
        #[test]
        fn fused_softmax_equals_the_decomposed_op(
            a in 1usize..6, b in 1usize..9, c in 1usize..40, dim in 0usize..3, seed in 0u64..1000,
        ) {
            let x = random([a, b, c], seed, 3.0);
            let w = random([a, b, c], seed + 1, 1.0);
            let run = |fused: bool| {
                let x = x.clone().detach().require_grad();
                let p = if fused { softmax(x.clone(), dim, Kernels::Fused) } else { softmax_decomposed(x.clone(), dim) };
                let value = to_vec(p.clone());
                let grads = (p * w.clone()).sum().backward();
                (value, to_vec(x.grad(&grads).expect("a gradient")))
            };
            let ((v, g), (v_ref, g_ref)) = (run(true), run(false));
            prop_assert!(rel_diff(&v, &v_ref) < 1e-6);
            prop_assert!(rel_diff(&g, &g_ref) < 1e-5);
        }

        /// Output within 2e-6 and the input, scale and shift gradients within 2e-5 (relative)
        /// of burn's LayerNorm. Rows of at least 4: with 2 or 3 features the normalized values
        /// barely depend on the input and both input gradients are rounding noise.
        #[test]
        fn fused_layer_norm_equals_burns(
            rows in 1usize..150, d in 4usize..70, seed in 0u64..1000,
        ) {
            let device = device();
            let mut norm = LayerNormConfig::new(d).init(&device);
            norm.gamma = norm.gamma.map(|g| (g + random([d], seed + 2, 0.3)).detach().require_grad());
            norm.beta = norm
                .beta
                .map(|p| p.map(|b| (b + random([d], seed + 3, 0.3)).detach().require_grad()));
            let x = random([rows, d], seed, 2.0).add_scalar(0.5);
            let w = random([rows, d], seed + 1, 1.0);
            let run = |fused: bool| {
                let x = x.clone().detach().require_grad();
                let y = if fused { layer_norm(&norm, x.clone(), Kernels::Fused) } else { norm.forward(x.clone()) };
                let value = to_vec(y.clone());
                let grads = (y * w.clone()).sum().backward();
                let beta = norm.beta.as_ref().expect("a shift").val();
                [
                    value,
                    to_vec(x.grad(&grads).expect("dx")),
                    to_vec(norm.gamma.val().grad(&grads).expect("dgamma")),
                    to_vec(beta.grad(&grads).expect("dbeta")),
                ]
            };
            let (f, r) = (run(true), run(false));
            prop_assert!(rel_diff(&f[0], &r[0]) < 2e-6, "output");
            for (i, name) in [(1, "x"), (2, "gamma"), (3, "beta")] {
                let e = rel_diff(&f[i], &r[i]);
                prop_assert!(e < 2e-5, "gradient of {}: {}", name, e);
            }
        }

        /// Value and gradient within 1e-6 (relative) of burn's GELU.
        #[test]
        fn fused_gelu_equals_burns(n in 1usize..3000, seed in 0u64..1000) {
            let x = random([n], seed, 3.0);
            let w = random([n], seed + 1, 1.0);
            let run = |fused: bool| {
                let x = x.clone().detach().require_grad();
                let y = if fused { gelu(x.clone(), Kernels::Fused) } else { burn::tensor::activation::gelu(x.clone()) };
                let value = to_vec(y.clone());
                let grads = (y * w.clone()).sum().backward();
                (value, to_vec(x.grad(&grads).expect("dx")))
            };
            let ((v, g), (v_ref, g_ref)) = (run(true), run(false));
            prop_assert!(rel_diff(&v, &v_ref) < 1e-6);
            prop_assert!(rel_diff(&g, &g_ref) < 1e-6);
        }
    }

    #[test]
    fn fused_attention_gradient_matches_finite_differences() {
        let shape = [1, 2, 3, 2];
        let inputs = [
            random(shape, 5, 1.0),
            random(shape, 6, 1.0),
            random(shape, 7, 1.0),
            random(shape, 8, 1.0),
        ];
        let key_padding = Some(mask(1, 3, 0b100));
        let grads = attention_run(true, &inputs, key_padding.clone());
        let loss = |inputs: &[Tensor<4>; 4]| -> f64 {
            let [q, k, v, w] = inputs.clone();
            let out = attention(q, k, v, key_padding.clone());
            to_vec(out * w).iter().map(|v| *v as f64).sum()
        };
        let h = 1e-2f32;
        for (slot, grad) in grads.iter().enumerate().skip(1) {
            let base = to_vec(inputs[slot - 1].clone());
            for (i, g) in grad.iter().enumerate() {
                let shifted = |e: f32| {
                    let mut vals = base.clone();
                    vals[i] += e;
                    let mut moved = inputs.clone();
                    moved[slot - 1] =
                        Tensor::<4>::from_data(TensorData::new(vals, shape), &device());
                    loss(&moved)
                };
                let numeric = (shifted(h) - shifted(-h)) / (2.0 * h as f64);
                assert!(
                    (numeric - *g as f64).abs() < 2e-3,
                    "input {slot}, element {i}: {numeric} vs {g}"
                );
            }
        }
        // The masked key's value gets no gradient.
        let dv = &grads[3];
        assert!(dv[2 * 2..3 * 2].iter().all(|g| *g == 0.0));
    }

    #[test]
    fn fused_attention_does_not_depend_on_the_thread_count() {
        let shape = [3, 2, 70, 8];
        let inputs = [
            random(shape, 9, 1.0),
            random(shape, 10, 1.0),
            random(shape, 11, 1.0),
            random(shape, 12, 1.0),
        ];
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a pool")
                .install(|| attention_run(true, &inputs, Some(mask(3, 70, 0x0f0f))))
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn inference_modules_on_autodiff_inputs_are_constants() {
        // A LayerNorm of the inference device applied to an autodiff input (Stage III's frozen
        // modules see such inputs): the fused op treats its parameters as constants.
        let norm = LayerNormConfig::new(8).init(&Device::flex());
        let x = random([5, 8], 21, 1.0).require_grad();
        let y = layer_norm(&norm, x.clone(), Kernels::Fused);
        let want = norm.forward(x.clone().without_autodiff());
        assert!(rel_diff(&to_vec(y.clone()), &to_vec(want)) < 2e-6);
        let grads = (y * random([5, 8], 22, 1.0)).sum().backward();
        assert!(x.grad(&grads).is_some());
        // And attention with keys and values of the inference device.
        let q = random([1, 2, 4, 3], 23, 1.0).require_grad();
        let k = random([1, 2, 4, 3], 24, 1.0).without_autodiff();
        let v = random([1, 2, 4, 3], 25, 1.0).without_autodiff();
        let out =
            crate::attention::attention(q.clone(), k.clone(), v.clone(), None, Kernels::Fused);
        let want = attention_decomposed(q.clone(), k.autodiff(), v.autodiff(), None);
        assert!(rel_diff(&to_vec(out), &to_vec(want)) < 2e-6);
    }

    #[test]
    fn masked_scores_are_large_and_finite() {
        assert!(MASKED_SCORE.is_finite() && MASKED_SCORE < -1e8);
    }
}
