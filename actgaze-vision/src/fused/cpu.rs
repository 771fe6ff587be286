//! The fused kernels' arithmetic on plain `f32` slices: row softmax and its backward, LayerNorm
//! and its backward, GELU and its derivative, and the two row passes of attention. No burn types,
//! so every kernel is tested against a scalar reference on its own.
//!
//! Loops are written so that LLVM vectorizes them, run through `pulp`'s AVX2 dispatch where the
//! CPU has it: [`exp`] and [`erf_and_gauss`] use only `+ - * /`, comparisons and selects, `abs`,
//! `copysign` and integer bit arithmetic, with a magic-number rounding instead of `round` (a
//! libm call without SSE4.1) and no `as` float-int cast (it saturates and does not vectorize).
//! Work is split over rows with rayon in chunks of a fixed size, and reductions across chunks
//! are summed in chunk order, so results do not depend on the number of threads.

use rayon::prelude::*;

/// Rows per rayon task of the row kernels: large enough to amortize a task, small enough to
/// balance two to sixteen threads. Fixed, so the reduction order never depends on the pool.
pub const ROWS_PER_TASK: usize = 64;

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in two so that `n * LN2_HI` is exact for |n| < 2^9 (Cody-Waite).
const LN2_HI: f32 = 355.0 / 512.0;
const LN2_LO: f32 = -2.121_944_4e-4;
// 1.5 * 2^23: adding and subtracting it rounds an f32 of magnitude < 2^22 to the nearest integer.
const ROUND_MAGIC: f32 = 12_582_912.0;
const EXP_MAX: f32 = 88.0;
const EXP_MIN: f32 = -87.0;

/// `e^x` in f32, vectorizable: `2^n * p(r)` with `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and a
/// degree-7 polynomial `p` (Cephes' `expf` minimax coefficients). Relative error below
/// `3e-7` (about 2.5 ulp) for `x` in `[-87, 88]` (`exp_error_is_bounded`); exactly `0` below
/// `-87` (so a masked score, `-1e9`, gives a probability of exactly zero), and `x` above `88`
/// is clamped to `88` (`e^88`, finite).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // Comparisons and selects, not `f32::min`/`max` (whose NaN rules do not vectorize).
    let xc = if x > EXP_MAX { EXP_MAX } else { x };
    let xc = if xc < EXP_MIN { EXP_MIN } else { xc };
    let t = xc * LOG2E + ROUND_MAGIC;
    let n = t - ROUND_MAGIC;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let p = p * r2 + r + 1.0;
    // n is an integer in [-126, 127], so the biased exponent is in [1, 254]: a normal power of
    // two. It is read from t's low mantissa bits (integer arithmetic that vectorizes; `n as i32`
    // saturates and does not).
    let n_bits = t.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    let v = p * scale;
    if x < EXP_MIN { 0.0 } else { v }
}

/// `erf(x)` and `e^{-x^2}` (the second reused by GELU's derivative), vectorizable:
/// Abramowitz and Stegun 7.1.26, `erf(x) = 1 - t (a1 + t (a2 + ...)) e^{-x^2}` with
/// `t = 1 / (1 + p |x|)`, absolute error `1.5e-7` in exact arithmetic and below `6e-7` in f32
/// (`erf_error_is_bounded`).
#[inline(always)]
pub fn erf_and_gauss(x: f32) -> (f32, f32) {
    const P: f32 = 0.327_591_1;
    const A1: f32 = 0.254_829_6;
    const A2: f32 = -0.284_496_74;
    const A3: f32 = 1.421_413_8;
    const A4: f32 = -1.453_152;
    const A5: f32 = 1.061_405_4;
    let a = x.abs();
    let t = 1.0 / (1.0 + P * a);
    let poly = t * (A1 + t * (A2 + t * (A3 + t * (A4 + t * A5))));
    let g = exp(-(a * a));
    let y = 1.0 - poly * g;
    (y.copysign(x), g)
}

/// Runs `f` compiled for the best instruction set the CPU has (AVX2 and FMA where present,
/// through `pulp`'s safe runtime dispatch), so that the loops inlined into it vectorize wider
/// than the SSE2 baseline. Every operation is still an IEEE `+ - * /` in a fixed order (Rust
/// never contracts `a * b + c` into an FMA), so results are the same on every instruction set.
#[inline(always)]
fn simd<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

/// Lanes of the lane-parallel reductions: sixteen independent partial sums, added pairwise at
/// the end, so the compiler can keep them in vector registers (a single running sum is a serial
/// dependency chain it may not reorder).
const LANES: usize = 16;

#[inline(always)]
fn reduce_lanes(mut acc: [f32; LANES]) -> f32 {
    let mut width = LANES / 2;
    while width > 0 {
        for i in 0..width {
            acc[i] += acc[i + width];
        }
        width /= 2;
    }
    acc[0]
}

/// `sum(x)` in a fixed lane-parallel order.
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    let (chunks, tail) = x.as_chunks::<LANES>();
    let mut acc = [0.0; LANES];
    for c in chunks {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    for (i, v) in tail.iter().enumerate() {
        acc[i] += v;
    }
    reduce_lanes(acc)
}

/// `sum(a * b)` in a fixed lane-parallel order.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ca, ta) = a.as_chunks::<LANES>();
    let (cb, tb) = b.as_chunks::<LANES>();
    let mut acc = [0.0; LANES];
    for (x, y) in ca.iter().zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    for (i, (x, y)) in ta.iter().zip(tb).enumerate() {
        acc[i] += x * y;
    }
    reduce_lanes(acc)
}

#[inline(always)]
fn max(x: &[f32]) -> f32 {
    let (chunks, tail) = x.as_chunks::<LANES>();
    let mut acc = [f32::NEG_INFINITY; LANES];
    for c in chunks {
        for i in 0..LANES {
            acc[i] = if c[i] > acc[i] { c[i] } else { acc[i] };
        }
    }
    for (i, &v) in tail.iter().enumerate() {
        acc[i] = if v > acc[i] { v } else { acc[i] };
    }
    acc.into_iter()
        .fold(f32::NEG_INFINITY, |m, v| if v > m { v } else { m })
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
// 1 / sqrt(2 pi)
const INV_SQRT_2PI: f32 = 0.398_942_3;
/// Elements per rayon task of the elementwise kernels.
const ELEMENTS_PER_TASK: usize = 16 * 1024;

/// Exact GELU `x Phi(x) = x (1 + erf(x / sqrt 2)) / 2`, elementwise. Absolute error at most
/// `2e-7 (1 + |x|)` against the f64 reference (`gelu_matches_the_f64_reference`).
pub fn gelu_forward(x: &[f32], y: &mut [f32]) {
    y.par_chunks_mut(ELEMENTS_PER_TASK)
        .zip(x.par_chunks(ELEMENTS_PER_TASK))
        .for_each(|(y, x)| {
            simd(
                #[inline(always)]
                || gelu_chunk(x, y),
            )
        });
}

#[inline(always)]
fn gelu_chunk(x: &[f32], y: &mut [f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        let (e, _) = erf_and_gauss(x * FRAC_1_SQRT_2);
        *y = 0.5 * x * (1.0 + e);
    }
}

/// GELU's input gradient `dy (Phi(x) + x phi(x))` (`phi` the normal density), in place on `dy`.
pub fn gelu_backward(x: &[f32], dy: &mut [f32]) {
    dy.par_chunks_mut(ELEMENTS_PER_TASK)
        .zip(x.par_chunks(ELEMENTS_PER_TASK))
        .for_each(|(dy, x)| {
            simd(
                #[inline(always)]
                || gelu_backward_chunk(x, dy),
            )
        });
}

#[inline(always)]
fn gelu_backward_chunk(x: &[f32], dy: &mut [f32]) {
    for (dy, &x) in dy.iter_mut().zip(x) {
        let (e, g) = erf_and_gauss(x * FRAC_1_SQRT_2);
        *dy *= 0.5 * (1.0 + e) + x * INV_SQRT_2PI * g;
    }
}

/// Softmax of each contiguous row of `len` values, in place.
pub fn softmax_rows(x: &mut [f32], len: usize) {
    x.par_chunks_mut(len * ROWS_PER_TASK).for_each(|rows| {
        simd(
            #[inline(always)]
            || softmax_chunk(rows, len),
        )
    });
}

#[inline(always)]
fn softmax_chunk(rows: &mut [f32], len: usize) {
    for row in rows.chunks_exact_mut(len) {
        softmax_row(row);
    }
}

/// Softmax of one row in place; returns the row's maximum and the reciprocal of its sum of
/// shifted exponentials, from which `p_j = exp(s_j - max) * inv_sum` is recomputed. (One
/// log-sum-exp value would lose the sum beside a masked row's `-1e9` maximum.)
#[inline(always)]
fn softmax_row(row: &mut [f32]) -> (f32, f32) {
    let m = max(row);
    for v in row.iter_mut() {
        *v = exp(*v - m);
    }
    let inv = 1.0 / sum(row);
    for v in row.iter_mut() {
        *v *= inv;
    }
    (m, inv)
}

/// Softmax's input gradient per row: `dx = p (dy - sum_j p_j dy_j)`, written into `dy`.
pub fn softmax_backward_rows(p: &[f32], dy: &mut [f32], len: usize) {
    dy.par_chunks_mut(len * ROWS_PER_TASK)
        .zip(p.par_chunks(len * ROWS_PER_TASK))
        .for_each(|(dy, p)| {
            simd(
                #[inline(always)]
                || softmax_backward_chunk(p, dy, len),
            )
        });
}

#[inline(always)]
fn softmax_backward_chunk(p: &[f32], dy: &mut [f32], len: usize) {
    for (dy, p) in dy.chunks_exact_mut(len).zip(p.chunks_exact(len)) {
        let d = dot(dy, p);
        for (g, &p) in dy.iter_mut().zip(p) {
            *g = p * (*g - d);
        }
    }
}

/// Per-row statistics LayerNorm's backward needs.
#[derive(Debug, Clone)]
pub struct RowStats {
    /// Row means.
    pub mean: Vec<f32>,
    /// Row reciprocal standard deviations `1 / sqrt(var + eps)` (biased variance).
    pub rstd: Vec<f32>,
}

/// LayerNorm over rows of `gamma.len()`: `y = (x - mean) * rstd * gamma + beta`.
pub fn layer_norm_forward(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    y: &mut [f32],
) -> RowStats {
    let d = gamma.len();
    let rows = x.len() / d;
    let mut mean = vec![0.0; rows];
    let mut rstd = vec![0.0; rows];
    y.par_chunks_mut(d * ROWS_PER_TASK)
        .zip(x.par_chunks(d * ROWS_PER_TASK))
        .zip(mean.par_chunks_mut(ROWS_PER_TASK))
        .zip(rstd.par_chunks_mut(ROWS_PER_TASK))
        .for_each(|(((y, x), mean), rstd)| {
            simd(
                #[inline(always)]
                || layer_norm_chunk(x, gamma, beta, eps, y, mean, rstd),
            )
        });
    RowStats { mean, rstd }
}

#[inline(always)]
fn layer_norm_chunk(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    y: &mut [f32],
    mean: &mut [f32],
    rstd: &mut [f32],
) {
    let d = gamma.len();
    for (((y, x), m), r) in y
        .chunks_exact_mut(d)
        .zip(x.chunks_exact(d))
        .zip(mean.iter_mut())
        .zip(rstd.iter_mut())
    {
        let mu = sum(x) / d as f32;
        for (y, &x) in y.iter_mut().zip(x) {
            *y = x - mu;
        }
        let rs = 1.0 / (dot(y, y) / d as f32 + eps).sqrt();
        for ((y, &g), &b) in y.iter_mut().zip(gamma).zip(beta) {
            *y = *y * rs * g + b;
        }
        *m = mu;
        *r = rs;
    }
}

/// LayerNorm's gradients: `(dx, dgamma, dbeta)` for upstream `dy`, `dx` written into `dy`.
///
/// `dx = rstd (g - mean(g) - xhat mean(g xhat))` with `g = dy * gamma`; `dgamma` and `dbeta`
/// are summed per chunk of [`ROWS_PER_TASK`] rows and then over chunks in order.
pub fn layer_norm_backward(
    x: &[f32],
    gamma: &[f32],
    stats: &RowStats,
    dy: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dy
        .par_chunks_mut(d * ROWS_PER_TASK)
        .zip(x.par_chunks(d * ROWS_PER_TASK))
        .zip(stats.mean.par_chunks(ROWS_PER_TASK))
        .zip(stats.rstd.par_chunks(ROWS_PER_TASK))
        .map(|(((dy, x), mean), rstd)| {
            simd(
                #[inline(always)]
                || layer_norm_backward_chunk(x, gamma, mean, rstd, dy),
            )
        })
        .collect();
    let mut dgamma = vec![0.0; d];
    let mut dbeta = vec![0.0; d];
    for (dg, db) in partials {
        for j in 0..d {
            dgamma[j] += dg[j];
            dbeta[j] += db[j];
        }
    }
    (dgamma, dbeta)
}

#[inline(always)]
fn layer_norm_backward_chunk(
    x: &[f32],
    gamma: &[f32],
    mean: &[f32],
    rstd: &[f32],
    dy: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let mut dg = vec![0.0; d];
    let mut db = vec![0.0; d];
    let mut xhat = vec![0.0; d];
    let mut g = vec![0.0; d];
    for (((dy, x), &mu), &rs) in dy
        .chunks_exact_mut(d)
        .zip(x.chunks_exact(d))
        .zip(mean)
        .zip(rstd)
    {
        for j in 0..d {
            let xh = (x[j] - mu) * rs;
            xhat[j] = xh;
            g[j] = dy[j] * gamma[j];
            dg[j] += dy[j] * xh;
            db[j] += dy[j];
        }
        let mg = sum(&g) / d as f32;
        let mgx = dot(&g, &xhat) / d as f32;
        for j in 0..d {
            dy[j] = rs * (g[j] - mg - xhat[j] * mgx);
        }
    }
    (dg, db)
}

/// Attention's forward row pass, in place on the raw scores `s = q k^T` (rows of `n_keys`):
/// `p = softmax(s * scale + bias)` with the row's `bias` (its batch's key mask), and returns
/// every row's maximum and reciprocal sum ([`RowSoftmax`]) of the scaled, biased scores.
/// `bias` holds `n_keys` values per batch element, each `rows_per_batch` rows long.
pub fn attention_probs(
    s: &mut [f32],
    n_keys: usize,
    scale: f32,
    bias: Option<&[f32]>,
    rows_per_batch: usize,
) -> Vec<RowSoftmax> {
    let rows = s.len() / n_keys;
    let mut stats = vec![
        RowSoftmax {
            max: 0.0,
            inv_sum: 0.0
        };
        rows
    ];
    s.par_chunks_mut(n_keys * ROWS_PER_TASK)
        .zip(stats.par_chunks_mut(ROWS_PER_TASK))
        .enumerate()
        .for_each(|(c, (s, stats))| {
            let first = c * ROWS_PER_TASK;
            simd(
                #[inline(always)]
                || attention_probs_chunk(s, stats, n_keys, scale, bias, first, rows_per_batch),
            )
        });
    stats
}

#[inline(always)]
fn attention_probs_chunk(
    s: &mut [f32],
    stats: &mut [RowSoftmax],
    n_keys: usize,
    scale: f32,
    bias: Option<&[f32]>,
    first_row: usize,
    rows_per_batch: usize,
) {
    for (i, (row, st)) in s.chunks_exact_mut(n_keys).zip(stats.iter_mut()).enumerate() {
        scale_and_bias(row, scale, bias, (first_row + i) / rows_per_batch);
        let (max, inv_sum) = softmax_row(row);
        *st = RowSoftmax { max, inv_sum };
    }
}

/// What attention's backward keeps of one query row's softmax (8 bytes instead of the row).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowSoftmax {
    /// The row's largest scaled, biased score.
    pub max: f32,
    /// `1 / sum_j exp(s_j - max)`.
    pub inv_sum: f32,
}

#[inline(always)]
fn scale_and_bias(row: &mut [f32], scale: f32, bias: Option<&[f32]>, batch: usize) {
    match bias {
        Some(bias) => {
            let n = row.len();
            for (v, &b) in row.iter_mut().zip(&bias[batch * n..(batch + 1) * n]) {
                *v = *v * scale + b;
            }
        }
        None => row.iter_mut().for_each(|v| *v *= scale),
    }
}

/// Attention's backward row pass: recomputes `p = exp(s * scale + bias - max) * inv_sum` in
/// place on the raw scores `s`, and turns `dp` (`= dO v^T`) into the raw scores' gradient
/// `ds = scale * p * (dp - D)` in place, with `D` the row's `sum(dO * O)` in `delta`.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward_rows(
    s: &mut [f32],
    dp: &mut [f32],
    rows: &[RowSoftmax],
    delta: &[f32],
    n_keys: usize,
    scale: f32,
    bias: Option<&[f32]>,
    rows_per_batch: usize,
) {
    s.par_chunks_mut(n_keys * ROWS_PER_TASK)
        .zip(dp.par_chunks_mut(n_keys * ROWS_PER_TASK))
        .zip(rows.par_chunks(ROWS_PER_TASK))
        .zip(delta.par_chunks(ROWS_PER_TASK))
        .enumerate()
        .for_each(|(c, (((s, dp), stats), delta))| {
            let first = c * ROWS_PER_TASK;
            simd(
                #[inline(always)]
                || {
                    attention_backward_chunk(
                        s,
                        dp,
                        stats,
                        delta,
                        scale,
                        bias,
                        first,
                        rows_per_batch,
                    )
                },
            )
        });
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn attention_backward_chunk(
    s: &mut [f32],
    dp: &mut [f32],
    stats: &[RowSoftmax],
    delta: &[f32],
    scale: f32,
    bias: Option<&[f32]>,
    first_row: usize,
    rows_per_batch: usize,
) {
    let n_keys = s.len() / stats.len();
    for (i, (((row, dp), st), &dd)) in s
        .chunks_exact_mut(n_keys)
        .zip(dp.chunks_exact_mut(n_keys))
        .zip(stats)
        .zip(delta)
        .enumerate()
    {
        scale_and_bias(row, scale, bias, (first_row + i) / rows_per_batch);
        let (m, inv) = (st.max, st.inv_sum);
        for p in row.iter_mut() {
            *p = exp(*p - m) * inv;
        }
        for (g, &p) in dp.iter_mut().zip(row.iter()) {
            *g = scale * p * (*g - dd);
        }
    }
}

/// `sum(a * b)` over each contiguous row of `len`.
pub fn row_dots(a: &[f32], b: &[f32], len: usize) -> Vec<f32> {
    let rows = a.len() / len;
    let mut out = vec![0.0; rows];
    out.par_chunks_mut(ROWS_PER_TASK)
        .zip(a.par_chunks(len * ROWS_PER_TASK))
        .zip(b.par_chunks(len * ROWS_PER_TASK))
        .for_each(|((out, a), b)| {
            simd(
                #[inline(always)]
                || row_dots_chunk(a, b, out),
            )
        });
    out
}

#[inline(always)]
fn row_dots_chunk(a: &[f32], b: &[f32], out: &mut [f32]) {
    let len = a.len() / out.len();
    for ((o, a), b) in out
        .iter_mut()
        .zip(a.chunks_exact(len))
        .zip(b.chunks_exact(len))
    {
        *o = dot(a, b);
    }
}

/// Part `part` of a packed projection `x`, `[b, n, parts, h, dk]` (a row-major `[b, n, parts *
/// h * dk]`, as a linear layer writes it), as heads first: `[b, h, n, dk]`.
pub fn heads_first(x: &[f32], [b, n, h, dk]: [usize; 4], parts: usize, part: usize) -> Vec<f32> {
    assert_eq!(
        x.len(),
        b * n * parts * h * dk,
        "a packed [b, n, parts, h, dk] tensor"
    );
    let mut out = vec![0.0; b * h * n * dk];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(n * dk).enumerate().for_each(|(c, dst)| {
        let (bi, hi) = (c / h, c % h);
        for (ni, row) in dst.chunks_exact_mut(dk).enumerate() {
            let src = ((bi * n + ni) * parts + part) * h * dk + hi * dk;
            row.copy_from_slice(&x[src..src + dk]);
        }
    });
    out
}

/// The inverse of [`heads_first`] for all parts at once: `parts[p]` is `[b, h, n, dk]`, `out`
/// is `[b, n, parts.len(), h, dk]` (row-major `[b, n, parts.len() * h * dk]`) and holds exactly
/// that many values.
pub fn heads_last_into(parts: &[&[f32]], [b, n, h, dk]: [usize; 4], out: &mut [f32]) {
    let count = parts.len();
    for p in parts {
        assert_eq!(p.len(), b * h * n * dk, "a [b, h, n, dk] tensor");
    }
    assert_eq!(
        out.len(),
        b * n * count * h * dk,
        "a [b, n, parts, h, dk] output"
    );
    if out.is_empty() {
        return;
    }
    out.par_chunks_mut(count * h * dk)
        .enumerate()
        .for_each(|(r, dst)| {
            let (bi, ni) = (r / n, r % n);
            for (pi, part) in parts.iter().enumerate() {
                for hi in 0..h {
                    let src = ((bi * h + hi) * n + ni) * dk;
                    let at = (pi * h + hi) * dk;
                    dst[at..at + dk].copy_from_slice(&part[src..src + dk]);
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed;
        move || {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    #[test]
    fn exp_error_is_bounded() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let want = (x as f64).exp();
            let rel = ((exp(x) as f64 - want) / want).abs();
            worst = worst.max(rel);
            x += 0.001_37;
        }
        assert!(worst < 3e-7, "worst relative error {worst:e}");
        assert_eq!(exp(-1.0e9), 0.0);
        assert_eq!(exp(-87.5), 0.0);
        assert!(exp(1.0e9).is_finite());
        assert_eq!(exp(0.0), 1.0);
    }

    fn erf(x: f32) -> f32 {
        erf_and_gauss(x).0
    }

    fn erf64(x: f64) -> f64 {
        // Series for |x| < 3 (converges fast enough in f64), 1 - tiny beyond.
        if x.abs() > 5.0 {
            return x.signum();
        }
        let mut sum = 0.0;
        let mut term = x;
        let mut n = 0.0;
        while term.abs() > 1e-17 || n < 5.0 {
            sum += term / (2.0 * n + 1.0);
            n += 1.0;
            term *= -x * x / n;
            if n > 200.0 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn erf_error_is_bounded() {
        let mut worst = 0.0f64;
        let mut x = -5.0f32;
        while x <= 5.0 {
            worst = worst.max((erf(x) as f64 - erf64(x as f64)).abs());
            x += 0.000_731;
        }
        assert!(worst < 6e-7, "worst absolute error {worst:e}");
        assert_eq!(erf(0.0), 0.0);
        assert_eq!(erf(-0.0).to_bits(), (-0.0f32).to_bits());
    }

    #[test]
    fn gelu_matches_the_f64_reference() {
        let xs: Vec<f32> = (0..20_001).map(|i| -10.0 + i as f32 * 0.001).collect();
        let mut y = vec![0.0; xs.len()];
        gelu_forward(&xs, &mut y);
        let mut dx = vec![1.0; xs.len()];
        gelu_backward(&xs, &mut dx);
        for ((&x, &y), &d) in xs.iter().zip(&y).zip(&dx) {
            let x64 = x as f64;
            let phi = 0.5 * (1.0 + erf64(x64 / 2f64.sqrt()));
            let want = x64 * phi;
            assert!(
                (y as f64 - want).abs() <= 2e-7 * (1.0 + x64.abs()),
                "gelu({x})"
            );
            let dwant = phi + x64 * (-x64 * x64 / 2.0).exp() / (2.0 * std::f64::consts::PI).sqrt();
            assert!(
                (d as f64 - dwant).abs() <= 4e-7 * (1.0 + x64.abs()),
                "gelu'({x})"
            );
        }
    }

    #[test]
    fn layer_norm_gradients_match_finite_differences() {
        let d = 5;
        let rows = 3;
        let mut r = lcg(7);
        let x: Vec<f32> = (0..d * rows).map(|_| r() * 2.0).collect();
        let gamma: Vec<f32> = (0..d).map(|_| 1.0 + r() * 0.5).collect();
        let beta: Vec<f32> = (0..d).map(|_| r()).collect();
        let w: Vec<f32> = (0..d * rows).map(|_| r()).collect();
        let loss = |x: &[f32], gamma: &[f32], beta: &[f32]| -> f64 {
            let mut y = vec![0.0; x.len()];
            layer_norm_forward(x, gamma, beta, 1e-5, &mut y);
            y.iter()
                .zip(&w)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum()
        };
        let mut y = vec![0.0; x.len()];
        let stats = layer_norm_forward(&x, &gamma, &beta, 1e-5, &mut y);
        let mut dx = w.clone();
        let (dg, db) = layer_norm_backward(&x, &gamma, &stats, &mut dx);
        let h = 1e-2f32;
        let fd = |f: &dyn Fn(f32) -> f64| (f(h) - f(-h)) / (2.0 * h as f64);
        for i in 0..x.len() {
            let num = fd(&|e| {
                let mut x2 = x.clone();
                x2[i] += e;
                loss(&x2, &gamma, &beta)
            });
            assert!(
                (num - dx[i] as f64).abs() < 2e-3,
                "dx[{i}] {num} vs {}",
                dx[i]
            );
        }
        for j in 0..d {
            let num = fd(&|e| {
                let mut g2 = gamma.clone();
                g2[j] += e;
                loss(&x, &g2, &beta)
            });
            assert!((num - dg[j] as f64).abs() < 2e-3, "dgamma[{j}]");
            let num = fd(&|e| {
                let mut b2 = beta.clone();
                b2[j] += e;
                loss(&x, &gamma, &b2)
            });
            assert!((num - db[j] as f64).abs() < 2e-3, "dbeta[{j}]");
        }
    }

    #[test]
    fn attention_rows_give_the_softmax_and_its_gradient() {
        let (rows, n) = (6, 7);
        let mut r = lcg(3);
        let raw: Vec<f32> = (0..rows * n).map(|_| r() * 4.0).collect();
        let bias: Vec<f32> = (0..2 * n)
            .map(|i| if i % 5 == 2 { -1.0e9 } else { 0.0 })
            .collect();
        let scale = 0.5;
        let mut p = raw.clone();
        let stats = attention_probs(&mut p, n, scale, Some(&bias), 3);
        for (i, row) in p.chunks(n).enumerate() {
            let b = &bias[(i / 3) * n..(i / 3 + 1) * n];
            let z: Vec<f64> = raw[i * n..(i + 1) * n]
                .iter()
                .zip(b)
                .map(|(s, b)| (*s * scale + b) as f64)
                .collect();
            let m = z.iter().cloned().fold(f64::MIN, f64::max);
            let sum: f64 = z.iter().map(|v| (v - m).exp()).sum();
            assert!((stats[i].max as f64 - m).abs() < 1e-5);
            assert!((stats[i].inv_sum as f64 * sum - 1.0).abs() < 1e-5);
            for (j, &pj) in row.iter().enumerate() {
                let want = (z[j] - m).exp() / sum;
                assert!((pj as f64 - want).abs() < 1e-6);
                if b[j] < 0.0 {
                    assert_eq!(pj, 0.0, "a masked key gets no probability");
                }
            }
        }
        // Backward: ds = scale * p * (dp - sum(p dp)) when delta = sum(p dp).
        let dp0: Vec<f32> = (0..rows * n).map(|_| r()).collect();
        let delta = row_dots(&p, &dp0, n);
        let mut s2 = raw.clone();
        let mut dp = dp0.clone();
        attention_backward_rows(&mut s2, &mut dp, &stats, &delta, n, scale, Some(&bias), 3);
        let mut want = dp0.clone();
        softmax_backward_rows(&p, &mut want, n);
        for ((a, b), (p2, p1)) in dp.iter().zip(&want).zip(s2.iter().zip(&p)) {
            assert!((a - scale * b).abs() < 1e-6);
            assert!((p2 - p1).abs() < 1e-6, "the recomputed probabilities");
        }
    }

    #[test]
    fn head_layouts_are_inverse_and_index_as_reshape_and_permute() {
        let dims @ [b, n, h, dk] = [2, 5, 3, 4];
        let x: Vec<f32> = (0..b * n * 3 * h * dk).map(|i| i as f32).collect();
        let parts: Vec<Vec<f32>> = (0..3).map(|p| heads_first(&x, dims, 3, p)).collect();
        // Element (bi, hi, ni, di) of part p is x[bi, ni, p, hi, di].
        for (p, part) in parts.iter().enumerate() {
            for (bi, hi, ni, di) in [(0, 0, 0, 0), (1, 2, 4, 3), (1, 0, 3, 1), (0, 1, 2, 2)] {
                let at = ((bi * h + hi) * n + ni) * dk + di;
                let src = (((bi * n + ni) * 3 + p) * h + hi) * dk + di;
                assert_eq!(part[at], x[src]);
            }
        }
        let refs: Vec<&[f32]> = parts.iter().map(Vec::as_slice).collect();
        let mut back = vec![0.0; x.len()];
        heads_last_into(&refs, dims, &mut back);
        assert_eq!(back, x);
        assert!(heads_first(&[], [0, 3, 2, 1], 3, 0).is_empty());
    }

    #[test]
    fn row_kernels_do_not_depend_on_the_thread_count() {
        let d = 24;
        let rows = ROWS_PER_TASK * 5 + 3;
        let mut r = lcg(11);
        let x: Vec<f32> = (0..d * rows).map(|_| r() * 3.0).collect();
        let dy: Vec<f32> = (0..d * rows).map(|_| r()).collect();
        let gamma: Vec<f32> = (0..d).map(|_| 1.0 + r()).collect();
        let beta = vec![0.1; d];
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            pool.install(|| {
                let mut y = vec![0.0; x.len()];
                let stats = layer_norm_forward(&x, &gamma, &beta, 1e-5, &mut y);
                let mut dx = dy.clone();
                let (dg, db) = layer_norm_backward(&x, &gamma, &stats, &mut dx);
                let mut p = x.clone();
                softmax_rows(&mut p, d);
                (y, dx, dg, db, p)
            })
        };
        assert_eq!(run(1), run(3));
    }
}
