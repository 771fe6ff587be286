//! Statistics for success rates: Wilson score intervals and the exact McNemar test for two
//! policies that met the same episodes.

/// The Wilson score interval of `successes` out of `n` at 95% confidence (z = 1.959964).
/// Returns `(0, 1)` for `n == 0`.
pub fn wilson95(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (k, n) = (successes as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The two-sided exact McNemar p-value from the discordant pairs: `b` episodes where only the
/// first policy succeeded and `c` where only the second did (binomial test of `min(b, c)` under
/// `p = 0.5`). 1.0 when there are no discordant pairs.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // P(X <= k) for X ~ Bin(n, 1/2), summed in log space for large n.
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_binom = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            ln_binom += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_binom + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// Discordant pair counts `(b, c)` of paired outcomes: `b` = first succeeded and second failed.
///
/// # Panics
/// When the two slices differ in length (they must be the same episodes).
pub fn discordant(first: &[bool], second: &[bool]) -> (usize, usize) {
    assert_eq!(
        first.len(),
        second.len(),
        "paired outcomes must cover the same episodes"
    );
    first
        .iter()
        .zip(second)
        .fold((0, 0), |(b, c), (&x, &y)| match (x, y) {
            (true, false) => (b + 1, c),
            (false, true) => (b, c + 1),
            _ => (b, c),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_reference_values() {
        // 18/20: Wilson 95% interval (0.6990, 0.9721).
        let (lo, hi) = wilson95(18, 20);
        assert!(
            (lo - 0.6990).abs() < 1e-3 && (hi - 0.9721).abs() < 1e-3,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson95(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3, "{hi}");
        assert_eq!(wilson95(0, 0), (0.0, 1.0));
    }

    #[test]
    fn mcnemar_matches_the_binomial_test() {
        // b = 1, c = 8: 2 * P(X <= 1 | n = 9) = 2 * 10/512 = 0.0390625.
        assert!((mcnemar_exact(1, 8) - 0.0390625).abs() < 1e-12);
        assert!((mcnemar_exact(8, 1) - 0.0390625).abs() < 1e-12);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        assert!(mcnemar_exact(0, 200) < 1e-50);
    }

    #[test]
    fn discordant_pairs_are_counted() {
        assert_eq!(
            discordant(&[true, true, false, false], &[true, false, true, true]),
            (1, 2)
        );
    }
}
