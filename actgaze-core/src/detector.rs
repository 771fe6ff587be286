//! A noise model of an open-vocabulary detector (Grounding-DINO-like) on the simulator's exact
//! object boxes, for the grounding baselines (CoT grounding, ReconVLA-style implicit grounding),
//! which are trained on boxes as an external detector would give them, and the normalized box
//! form ([`NormBox`]) that those models predict.
//!
//! ```
//! use actgaze_core::{DetectorNoise, NormBox, PixelBox};
//! use rand::SeedableRng;
//!
//! let noise = DetectorNoise::default();
//! noise.validate()?;
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let exact = PixelBox { x0: 20.0, y0: 30.0, x1: 28.0, y1: 36.0 };
//! if let Some(seen) = noise.detect(Some(exact), 64, &mut rng) {
//!     let target = NormBox::from_pixels(&seen, 64); // what a grounding model regresses
//!     assert!(target.w > 0.0 && target.w <= 1.0);
//! }
//! assert_eq!(DetectorNoise::exact().detect(Some(exact), 64, &mut rng), Some(exact));
//! # Ok::<(), actgaze_core::CoreError>(())
//! ```
//!
//! # The model
//!
//! For an exact box of width `w` and height `h` ([`DetectorNoise::detect`]):
//! 1. a box whose shorter side is below `min_side_px` is missed (too small to detect);
//! 2. otherwise the object is missed with probability `miss_rate`;
//! 3. otherwise the centre moves by `center_jitter * w * n_x` and `center_jitter * h * n_y`, and
//!    width and height are scaled by `exp(scale_sigma * n_w)` and `exp(scale_sigma * n_h)`
//!    about the moved centre, with `n_*` independent standard normals (`rand_distr`);
//! 4. the box is clipped to the image `[0, side]^2` (missed if nothing is left).
//!
//! The random draws per call are fixed (one uniform for the miss, then four normals for a
//! detection), so the same seed gives the same boxes.
//!
//! # The defaults
//!
//! Grounding-DINO-class detectors localize small tabletop objects with a box IoU of about
//! 0.7-0.8 to the annotation when they find them, and miss a share of the small or occluded
//! ones. The defaults are chosen to match: `center_jitter = 0.08` and `scale_sigma = 0.10` give
//! a mean IoU of detected boxes to the exact box of **0.751** (0.7506, with a miss rate of
//! 0.1002, measured over 20,000 draws on a 10 x 10 px box away from the image edges: the test
//! `the_defaults_give_a_mean_iou_of_about_three_quarters`); `miss_rate = 0.10` misses one in ten
//! clearly visible objects; and `min_side_px = 2.0` misses objects less than two pixels across
//! at 64-px views (the thin hose seen from the head camera, a part mostly hidden behind the
//! fingers): about 6 % of the visible object boxes of clean expert episodes at 64 px, so about
//! 16 % of all visible objects go undetected. The model is per frame and independent across
//! frames and views; a real detector's errors are correlated in time, which this does not
//! model, and it never returns a false positive on a distractor.

use rand::Rng;
use rand_distr::StandardNormal;

use crate::error::{CoreError, Result};
use crate::sgt::PixelBox;

/// How an open-vocabulary detector (Grounding-DINO-like) errs on the simulator's exact object boxes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorNoise {
    /// Std of the box centre's offset, as a fraction of the box's width (x) and height (y).
    pub center_jitter: f32,
    /// Std of the log scale factor of width and height (drawn independently per axis).
    pub scale_sigma: f32,
    /// Probability that a visible object is not detected.
    pub miss_rate: f32,
    /// Boxes smaller than this many pixels on their shorter side are missed (small objects).
    pub min_side_px: f32,
}

impl Default for DetectorNoise {
    /// Mean IoU 0.75 of detected boxes, 10 % misses of clearly visible objects, objects under
    /// 2 px across missed (see the module documentation for the reasons).
    fn default() -> Self {
        DetectorNoise {
            center_jitter: 0.08,
            scale_sigma: 0.10,
            miss_rate: 0.10,
            min_side_px: 2.0,
        }
    }
}

impl DetectorNoise {
    /// Rejects negative or non-finite values and a `miss_rate` outside [0, 1], naming the field
    /// as `grounding.detector.<field>`.
    ///
    /// # Errors
    /// [`CoreError::Config`] naming the first offending field.
    pub fn validate(&self) -> Result<()> {
        let field = |name: &str| format!("grounding.detector.{name}");
        for (name, v) in [
            ("center_jitter", self.center_jitter),
            ("scale_sigma", self.scale_sigma),
            ("min_side_px", self.min_side_px),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(CoreError::config(
                    field(name),
                    format!("{v} must be a finite number >= 0"),
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.miss_rate) {
            return Err(CoreError::config(
                field("miss_rate"),
                format!("{} must be a probability in [0, 1]", self.miss_rate),
            ));
        }
        Ok(())
    }

    /// No noise at all (the oracle setting): jitter 0, scale 0, miss 0, min_side 0.
    pub fn exact() -> Self {
        DetectorNoise {
            center_jitter: 0.0,
            scale_sigma: 0.0,
            miss_rate: 0.0,
            min_side_px: 0.0,
        }
    }

    /// The detection of one exact box in an image of side `side` px: None when missed (or when
    /// `exact` is None), else the jittered, rescaled box clipped to [0, side]^2.
    ///
    /// Also `None` when the noisy box lies wholly outside the image. With [`DetectorNoise::exact`]
    /// a box of positive area inside the image comes back unchanged, bit for bit. `self` should
    /// be validated; `rng` is drawn from only when `exact` is a box of at least `min_side_px`.
    pub fn detect(
        &self,
        exact: Option<PixelBox>,
        side: usize,
        rng: &mut impl Rng,
    ) -> Option<PixelBox> {
        let b = exact?;
        let (w, h) = (b.x1 - b.x0, b.y1 - b.y0);
        if w.min(h) < self.min_side_px {
            return None;
        }
        if rng.random::<f32>() < self.miss_rate {
            return None;
        }
        let mut normal = || rng.sample::<f32, _>(StandardNormal);
        let dx = self.center_jitter * w * normal();
        let dy = self.center_jitter * h * normal();
        // Half the growth of each side; exactly zero when scale_sigma is 0 (exp(0) = 1).
        let gx = 0.5 * w * ((self.scale_sigma * normal()).exp() - 1.0);
        let gy = 0.5 * h * ((self.scale_sigma * normal()).exp() - 1.0);
        PixelBox {
            x0: b.x0 + dx - gx,
            y0: b.y0 + dy - gy,
            x1: b.x1 + dx + gx,
            y1: b.y1 + dy + gy,
        }
        .clip(side as f32)
    }
}

/// The intersection over union of two boxes (0 when both are empty).
pub fn box_iou(a: &PixelBox, b: &PixelBox) -> f32 {
    let inter = PixelBox {
        x0: a.x0.max(b.x0),
        y0: a.y0.max(b.y0),
        x1: a.x1.min(b.x1),
        y1: a.y1.min(b.y1),
    }
    .area();
    let union = a.area() + b.area() - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// A box in normalized image coordinates [0, 1] (centre x, centre y, width, height), the form
/// the models predict.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NormBox {
    /// Centre x as a fraction of the image side.
    pub cx: f32,
    /// Centre y as a fraction of the image side.
    pub cy: f32,
    /// Width as a fraction of the image side.
    pub w: f32,
    /// Height as a fraction of the image side.
    pub h: f32,
}

impl NormBox {
    /// The normalized form of a pixel box in an image of side `side` px.
    pub fn from_pixels(b: &PixelBox, side: usize) -> Self {
        let s = side as f32;
        NormBox {
            cx: 0.5 * (b.x0 + b.x1) / s,
            cy: 0.5 * (b.y0 + b.y1) / s,
            w: (b.x1 - b.x0) / s,
            h: (b.y1 - b.y0) / s,
        }
    }

    /// The pixel box in an image of side `side` px (the inverse of [`NormBox::from_pixels`] up
    /// to rounding).
    pub fn to_pixels(&self, side: usize) -> PixelBox {
        let s = side as f32;
        PixelBox {
            x0: (self.cx - 0.5 * self.w) * s,
            y0: (self.cy - 0.5 * self.h) * s,
            x1: (self.cx + 0.5 * self.w) * s,
            y1: (self.cy + 0.5 * self.h) * s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const DRAWS: usize = 20_000;
    const SIDE: usize = 64;

    /// A 10 x 10 px box in the middle of a 64-px image: clipping never touches its detections.
    fn central() -> PixelBox {
        PixelBox {
            x0: 27.0,
            y0: 27.0,
            x1: 37.0,
            y1: 37.0,
        }
    }

    fn std(v: &[f64]) -> f64 {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0)).sqrt()
    }

    #[test]
    fn exact_returns_the_input_box_unchanged_and_the_defaults_validate() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let exact = DetectorNoise::exact();
        exact.validate().expect("valid");
        DetectorNoise::default().validate().expect("valid");
        for b in [
            central(),
            PixelBox {
                x0: 0.0,
                y0: 12.5,
                x1: 0.5,
                y1: 64.0,
            },
        ] {
            for _ in 0..100 {
                assert_eq!(exact.detect(Some(b), SIDE, &mut rng), Some(b));
            }
        }
        assert_eq!(exact.detect(None, SIDE, &mut rng), None);
        assert_eq!(DetectorNoise::default().detect(None, SIDE, &mut rng), None);
    }

    #[test]
    fn the_empirical_miss_rate_centre_jitter_and_log_scale_match_the_parameters() {
        let noise = DetectorNoise {
            center_jitter: 0.1,
            scale_sigma: 0.15,
            miss_rate: 0.2,
            min_side_px: 2.0,
        };
        let b = central();
        let (w, h) = (b.x1 - b.x0, b.y1 - b.y0);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (mut misses, mut dx, mut dy, mut lw, mut lh) = (0, vec![], vec![], vec![], vec![]);
        for _ in 0..DRAWS {
            let Some(d) = noise.detect(Some(b), SIDE, &mut rng) else {
                misses += 1;
                continue;
            };
            let n = NormBox::from_pixels(&d, SIDE);
            let e = NormBox::from_pixels(&b, SIDE);
            dx.push(f64::from((n.cx - e.cx) * SIDE as f32 / w));
            dy.push(f64::from((n.cy - e.cy) * SIDE as f32 / h));
            lw.push(f64::from(((d.x1 - d.x0) / w).ln()));
            lh.push(f64::from(((d.y1 - d.y0) / h).ln()));
        }
        let rate = misses as f64 / DRAWS as f64;
        assert!((rate - 0.2).abs() < 0.01, "miss rate {rate}");
        for (what, v, want) in [
            ("centre x / w", &dx, 0.1),
            ("centre y / h", &dy, 0.1),
            ("log(w'/w)", &lw, 0.15),
            ("log(h'/h)", &lh, 0.15),
        ] {
            let s = std(v);
            assert!(
                (s / want - 1.0).abs() < 0.05,
                "{what}: std {s}, want {want}"
            );
        }
    }

    #[test]
    fn the_defaults_give_a_mean_iou_of_about_three_quarters() {
        let noise = DetectorNoise::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (mut sum, mut found) = (0.0f64, 0usize);
        for _ in 0..DRAWS {
            if let Some(d) = noise.detect(Some(central()), SIDE, &mut rng) {
                sum += f64::from(box_iou(&d, &central()));
                found += 1;
            }
        }
        let mean = sum / found as f64;
        let miss = 1.0 - found as f64 / DRAWS as f64;
        println!("defaults: mean IoU {mean:.4}, miss rate {miss:.4}");
        assert!((0.70..=0.80).contains(&mean), "mean IoU {mean}");
        assert!((miss - 0.10).abs() < 0.01, "miss rate {miss}");
    }

    #[test]
    fn boxes_below_min_side_are_missed() {
        let noise = DetectorNoise {
            miss_rate: 0.0,
            ..DetectorNoise::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let thin = PixelBox {
            x0: 20.0,
            y0: 10.0,
            x1: 21.5,
            y1: 30.0,
        };
        let wide_enough = PixelBox { x1: 22.0, ..thin };
        for _ in 0..1000 {
            assert_eq!(noise.detect(Some(thin), SIDE, &mut rng), None);
            assert!(noise.detect(Some(wide_enough), SIDE, &mut rng).is_some());
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_detections() {
        let noise = DetectorNoise::default();
        let run = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..200)
                .map(|_| noise.detect(Some(central()), SIDE, &mut rng))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn validate_names_the_offending_field() {
        let check = |noise: DetectorNoise, field: &str| {
            let err = noise.validate().expect_err("invalid");
            assert!(
                matches!(&err, CoreError::Config { field: f, .. } if f == field),
                "{err}"
            );
            assert!(err.to_string().contains(field), "{err}");
        };
        let d = DetectorNoise::default();
        check(
            DetectorNoise {
                miss_rate: 1.5,
                ..d
            },
            "grounding.detector.miss_rate",
        );
        check(
            DetectorNoise {
                miss_rate: f32::NAN,
                ..d
            },
            "grounding.detector.miss_rate",
        );
        check(
            DetectorNoise {
                center_jitter: f32::NAN,
                ..d
            },
            "grounding.detector.center_jitter",
        );
        check(
            DetectorNoise {
                scale_sigma: -0.1,
                ..d
            },
            "grounding.detector.scale_sigma",
        );
        check(
            DetectorNoise {
                min_side_px: f32::INFINITY,
                ..d
            },
            "grounding.detector.min_side_px",
        );
    }

    #[test]
    fn the_config_form_fills_defaults_and_rejects_unknown_keys() {
        let n: DetectorNoise = toml::from_str("miss_rate = 0.25").expect("parses");
        assert_eq!(
            n,
            DetectorNoise {
                miss_rate: 0.25,
                ..DetectorNoise::default()
            }
        );
        assert!(toml::from_str::<DetectorNoise>("miss = 0.25").is_err());
    }

    fn any_box() -> impl Strategy<Value = PixelBox> {
        (0.0f32..60.0, 0.0f32..60.0, 0.5f32..40.0, 0.5f32..40.0).prop_map(|(x, y, w, h)| PixelBox {
            x0: x,
            y0: y,
            x1: (x + w).min(64.0),
            y1: (y + h).min(64.0),
        })
    }

    proptest! {
        #[test]
        fn detections_lie_inside_the_image_and_are_ordered(
            b in any_box(),
            seed in any::<u64>(),
            jitter in 0.0f32..1.0,
            scale in 0.0f32..1.5,
        ) {
            let noise = DetectorNoise {
                center_jitter: jitter,
                scale_sigma: scale,
                miss_rate: 0.1,
                min_side_px: 0.0,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for _ in 0..20 {
                if let Some(d) = noise.detect(Some(b), SIDE, &mut rng) {
                    prop_assert!(d.x0 >= 0.0 && d.y0 >= 0.0, "{d:?}");
                    prop_assert!(d.x1 <= SIDE as f32 && d.y1 <= SIDE as f32, "{d:?}");
                    prop_assert!(d.x0 <= d.x1 && d.y0 <= d.y1, "{d:?}");
                    let iou = box_iou(&d, &b);
                    prop_assert!((0.0..=1.0).contains(&iou));
                }
            }
        }

        #[test]
        fn norm_boxes_round_trip(b in any_box(), side in prop::sample::select(vec![32usize, 64, 224])) {
            let s = side as f32 / 64.0;
            let b = PixelBox { x0: b.x0 * s, y0: b.y0 * s, x1: b.x1 * s, y1: b.y1 * s };
            let n = NormBox::from_pixels(&b, side);
            prop_assert!((0.0..=1.0).contains(&n.cx) && (0.0..=1.0).contains(&n.cy));
            prop_assert!(n.w > 0.0 && n.w <= 1.0 && n.h > 0.0 && n.h <= 1.0);
            let back = n.to_pixels(side);
            let tol = 1e-5 * side as f32;
            prop_assert!((back.x0 - b.x0).abs() < tol && (back.x1 - b.x1).abs() < tol, "{b:?} {back:?}");
            prop_assert!((back.y0 - b.y0).abs() < tol && (back.y1 - b.y1).abs() < tol, "{b:?} {back:?}");
            prop_assert!((box_iou(&back, &b) - 1.0).abs() < 1e-4);
        }
    }

    #[test]
    fn iou_of_known_boxes() {
        let a = PixelBox {
            x0: 0.0,
            y0: 0.0,
            x1: 2.0,
            y1: 2.0,
        };
        let b = PixelBox {
            x0: 1.0,
            y0: 0.0,
            x1: 3.0,
            y1: 2.0,
        };
        assert!((box_iou(&a, &b) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(box_iou(&a, &a), 1.0);
        let far = PixelBox {
            x0: 5.0,
            y0: 5.0,
            x1: 6.0,
            y1: 6.0,
        };
        assert_eq!(box_iou(&a, &far), 0.0);
    }
}
