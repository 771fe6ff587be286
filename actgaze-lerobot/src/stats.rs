//! `meta/stats.json`: per-feature statistics over every frame, in LeRobot's layout (`min`,
//! `max`, `mean`, `std`, `count`, and the quantiles `q01` .. `q99`; images per channel in
//! [0, 1] with shape `[3, 1, 1]`).

use actgaze_core::normalizer::quantile;
use serde_json::{Map, Value, json};

/// The quantiles LeRobot stores beside the moments.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Statistics of `rows` (each `width` values), element-wise, as LeRobot's JSON object; `min`
/// and `max` of an integer feature (`integer`) are written as integers, as LeRobot does.
pub fn vector_stats(rows: &[f64], width: usize, integer: bool) -> Value {
    let n = rows.len().checked_div(width).unwrap_or(0);
    let col = |j: usize| -> Vec<f64> { (0..n).map(|i| rows[i * width + j]).collect() };
    let cols: Vec<Vec<f64>> = (0..width).map(col).collect();
    let each = |f: &dyn Fn(&[f64]) -> f64| -> Value {
        Value::Array(cols.iter().map(|c| json!(f(c))).collect())
    };
    let mean = |c: &[f64]| c.iter().sum::<f64>() / c.len().max(1) as f64;
    let mut out = Map::new();
    let extreme = |max: bool| -> Value {
        Value::Array(
            cols.iter()
                .map(|c| {
                    let v = if max {
                        c.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                    } else {
                        c.iter().copied().fold(f64::INFINITY, f64::min)
                    };
                    if integer { json!(v as i64) } else { json!(v) }
                })
                .collect(),
        )
    };
    out.insert("min".into(), extreme(false));
    out.insert("max".into(), extreme(true));
    out.insert("mean".into(), each(&mean));
    out.insert(
        "std".into(),
        each(&|c| {
            let m = mean(c);
            (c.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / c.len().max(1) as f64).sqrt()
        }),
    );
    out.insert("count".into(), json!([n]));
    for (name, q) in QUANTILES {
        out.insert(
            name.into(),
            each(&|c| {
                let mut s = c.to_vec();
                s.sort_by(f64::total_cmp);
                quantile(&s, q)
            }),
        );
    }
    Value::Object(out)
}

/// Per-channel statistics of channel-first frames `[n, 3, side, side]` in [0, 1], each value
/// nested as `[[[v]], [[v]], [[v]]]` (shape `[3, 1, 1]`), as LeRobot writes for images.
pub fn image_stats(frames: &[u8], side: usize) -> Value {
    let plane = side * side;
    let n = frames.len() / (3 * plane).max(1);
    let mut sum = [0f64; 3];
    let mut sq = [0f64; 3];
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    let mut hist = [[0u64; 256]; 3];
    for f in 0..n {
        for c in 0..3 {
            let p = &frames[(f * 3 + c) * plane..(f * 3 + c + 1) * plane];
            for &b in p {
                let x = b as f64 / 255.0;
                sum[c] += x;
                sq[c] += x * x;
                min[c] = min[c].min(x);
                max[c] = max[c].max(x);
                hist[c][b as usize] += 1;
            }
        }
    }
    let total = (n * plane).max(1) as f64;
    let nest = |v: [f64; 3]| json!([[[v[0]]], [[v[1]]], [[v[2]]]]);
    let mean = sum.map(|s| s / total);
    let std: [f64; 3] =
        std::array::from_fn(|c| (sq[c] / total - mean[c] * mean[c]).max(0.0).sqrt());
    let mut out = Map::new();
    out.insert("min".into(), nest(min));
    out.insert("max".into(), nest(max));
    out.insert("mean".into(), nest(mean));
    out.insert("std".into(), nest(std));
    out.insert("count".into(), json!([n]));
    for (name, q) in QUANTILES {
        let v: [f64; 3] = std::array::from_fn(|c| {
            let target = q * total;
            let mut acc = 0f64;
            for (b, &k) in hist[c].iter().enumerate() {
                acc += k as f64;
                if acc >= target {
                    return b as f64 / 255.0;
                }
            }
            1.0
        });
        out.insert(name.into(), nest(v));
    }
    Value::Object(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_stats_are_element_wise() {
        let s = vector_stats(&[1.0, 10.0, 3.0, 30.0], 2, false);
        assert_eq!(s["min"], json!([1.0, 10.0]));
        assert_eq!(s["max"], json!([3.0, 30.0]));
        assert_eq!(s["mean"], json!([2.0, 20.0]));
        assert_eq!(s["std"], json!([1.0, 10.0]));
        assert_eq!(s["count"], json!([2]));
        assert_eq!(s["q50"], json!([2.0, 20.0]));
        assert_eq!(vector_stats(&[1.0, 3.0], 1, true)["max"], json!([3]));
    }

    #[test]
    fn image_stats_are_per_channel_in_unit_range() {
        // One 1x1 frame: red 255, green 0, blue 51.
        let s = image_stats(&[255, 0, 51], 1);
        assert_eq!(s["mean"], json!([[[1.0]], [[0.0]], [[0.2]]]));
        assert_eq!(s["std"], json!([[[0.0]], [[0.0]], [[0.0]]]));
    }
}
