//! Multi-view image buffers `[views, 3, side, side]` (f32 in [0, 1]) and the two counterfactual
//! interventions of the paper: masking a whole camera view and blurring one candidate region.

use crate::candidates::Candidate;
use crate::error::{CoreError, Result};
use crate::grid::PatchGrid;

/// A stack of square RGB views, channel-first: `[views, 3, side, side]`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiViewImage {
    views: usize,
    grid: PatchGrid,
    data: Vec<f32>,
}

/// What a masked camera view is filled with.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum MaskFill {
    /// Black.
    Zero,
    /// A constant RGB colour (for example the dataset mean).
    Mean([f32; 3]),
}

/// One counterfactual intervention `I(I_t; S)` on a multi-view observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Intervention {
    /// Camera level: `S` is the whole view.
    MaskView {
        /// The view to replace.
        view: usize,
        /// The fill.
        fill: MaskFill,
    },
    /// Patch level: `S` is one candidate block, replaced by a Gaussian-blurred copy.
    BlurRegion {
        /// The view the block lies in.
        view: usize,
        /// The block.
        candidate: Candidate,
        /// Gaussian standard deviation in pixels.
        sigma: f32,
    },
}

impl Intervention {
    /// The view this intervention touches; every other view stays bit-identical.
    pub fn view(&self) -> usize {
        match *self {
            Intervention::MaskView { view, .. } | Intervention::BlurRegion { view, .. } => view,
        }
    }
}

impl MultiViewImage {
    /// A black image of `views` views of `side` pixels.
    ///
    /// # Errors
    /// [`CoreError::ImageSide`] when `side` is not a positive multiple of 16.
    pub fn zeros(views: usize, side: usize) -> Result<Self> {
        let grid = PatchGrid::new(side)?;
        Ok(MultiViewImage {
            views,
            grid,
            data: vec![0.0; views * 3 * side * side],
        })
    }

    /// Wraps a `[views, 3, side, side]` buffer.
    ///
    /// # Errors
    /// [`CoreError::ImageSide`] for a bad side, [`CoreError::Shape`] for a bad length.
    pub fn from_vec(views: usize, side: usize, data: Vec<f32>) -> Result<Self> {
        let grid = PatchGrid::new(side)?;
        let expected = views * 3 * side * side;
        if data.len() != expected {
            return Err(CoreError::shape(
                "MultiViewImage data",
                format!("{expected} = [{views}, 3, {side}, {side}]"),
                data.len(),
            ));
        }
        Ok(MultiViewImage { views, grid, data })
    }

    /// Number of views.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Image side in pixels.
    pub fn side(&self) -> usize {
        self.grid.side()
    }

    /// The patch grid of every view.
    pub fn grid(&self) -> PatchGrid {
        self.grid
    }

    /// The whole buffer, `[views, 3, side, side]`.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The whole buffer, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consumes the image into its buffer.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    fn view_len(&self) -> usize {
        3 * self.side() * self.side()
    }

    /// View `v` as `[3, side, side]`.
    ///
    /// # Panics
    /// When `v >= views`.
    pub fn view(&self, v: usize) -> &[f32] {
        let n = self.view_len();
        &self.data[v * n..(v + 1) * n]
    }

    /// View `v` as `[3, side, side]`, mutable.
    ///
    /// # Panics
    /// When `v >= views`.
    pub fn view_mut(&mut self, v: usize) -> &mut [f32] {
        let n = self.view_len();
        &mut self.data[v * n..(v + 1) * n]
    }

    fn check_view(&self, view: usize) -> Result<()> {
        if view >= self.views {
            return Err(CoreError::Index {
                what: "view",
                index: view,
                len: self.views,
            });
        }
        Ok(())
    }

    /// Applies `intervention` in place.
    ///
    /// # Errors
    /// [`CoreError::Index`] when the view does not exist.
    pub fn apply(&mut self, intervention: &Intervention) -> Result<()> {
        match *intervention {
            Intervention::MaskView { view, fill } => self.mask_view(view, fill),
            Intervention::BlurRegion {
                view,
                candidate,
                sigma,
            } => {
                let rect = candidate.pixels(self.grid.patch_side());
                self.blur_region(view, rect, sigma)
            }
        }
    }

    /// Camera-level intervention: replaces view `view` by a constant.
    ///
    /// # Errors
    /// [`CoreError::Index`] when the view does not exist.
    pub fn mask_view(&mut self, view: usize, fill: MaskFill) -> Result<()> {
        self.check_view(view)?;
        let colour = match fill {
            MaskFill::Zero => [0.0; 3],
            MaskFill::Mean(c) => c,
        };
        let plane = self.side() * self.side();
        for (c, chunk) in self.view_mut(view).chunks_exact_mut(plane).enumerate() {
            chunk.fill(colour[c]);
        }
        Ok(())
    }

    /// Patch-level intervention: replaces the pixel rectangle `(y0, x0, y1, x1)` (exclusive ends)
    /// of view `view` by a separable Gaussian blur of the whole view with standard deviation
    /// `sigma` pixels (borders replicated). Pixels outside the rectangle stay bit-identical; as
    /// `sigma` goes to 0 the blur tends to the identity.
    ///
    /// # Errors
    /// [`CoreError::Index`] for a missing view, [`CoreError::Shape`] for a rectangle outside the
    /// image.
    pub fn blur_region(
        &mut self,
        view: usize,
        rect: (usize, usize, usize, usize),
        sigma: f32,
    ) -> Result<()> {
        self.check_view(view)?;
        let side = self.side();
        let (y0, x0, y1, x1) = rect;
        if y0 >= y1 || x0 >= x1 || y1 > side || x1 > side {
            return Err(CoreError::shape(
                "blur rectangle",
                format!("inside 0..{side} with y0 < y1, x0 < x1"),
                format!("{rect:?}"),
            ));
        }
        let kernel = gaussian_kernel(sigma);
        let radius = kernel.len() / 2;
        let w = x1 - x0;
        // Rows that the vertical pass reads: the rectangle plus a halo, clamped to the image.
        let ry0 = y0.saturating_sub(radius);
        let ry1 = (y1 + radius).min(side);
        let plane = side * side;
        let mut horiz = vec![0.0f32; (ry1 - ry0) * w];
        for channel in self.view_mut(view).chunks_exact_mut(plane) {
            // Horizontal pass over the halo rows, only the rectangle's columns.
            for (hy, y) in (ry0..ry1).enumerate() {
                let row = &channel[y * side..(y + 1) * side];
                for (hx, x) in (x0..x1).enumerate() {
                    let mut acc = 0.0f32;
                    for (k, &wk) in kernel.iter().enumerate() {
                        let xi = (x + k).saturating_sub(radius).min(side - 1);
                        acc += wk * row[xi];
                    }
                    horiz[hy * w + hx] = acc;
                }
            }
            // Vertical pass, written into the rectangle only.
            for y in y0..y1 {
                for hx in 0..w {
                    let mut acc = 0.0f32;
                    for (k, &wk) in kernel.iter().enumerate() {
                        // The halo spans every clamped row within `radius` of the rectangle.
                        let hy = (y + k).saturating_sub(radius).min(side - 1) - ry0;
                        acc += wk * horiz[hy * w + hx];
                    }
                    channel[y * side + x0 + hx] = acc;
                }
            }
        }
        Ok(())
    }
}

/// A normalized 1-D Gaussian kernel of radius `ceil(3 sigma)`; `[1.0]` for `sigma` near 0.
pub fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    if sigma.is_nan() || sigma <= 1e-3 {
        return vec![1.0];
    }
    let radius = (3.0 * sigma).ceil() as usize;
    let mut k: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let d = i as f32 - radius as f32;
            (-0.5 * d * d / (sigma * sigma)).exp()
        })
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    k
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::candidates::CandidateSet;
    use proptest::prelude::*;

    fn noise_image(views: usize, side: usize, seed: u64) -> MultiViewImage {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let data = (0..views * 3 * side * side)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        MultiViewImage::from_vec(views, side, data).expect("valid shape")
    }

    /// The straightforward reference: blur the whole view, then copy the rectangle.
    fn blur_reference(
        img: &MultiViewImage,
        view: usize,
        rect: (usize, usize, usize, usize),
        sigma: f32,
    ) -> MultiViewImage {
        let side = img.side();
        let k = gaussian_kernel(sigma);
        let r = k.len() / 2;
        let mut out = img.clone();
        for c in 0..3 {
            let src = &img.view(view)[c * side * side..(c + 1) * side * side];
            let mut tmp = vec![0.0f32; side * side];
            for y in 0..side {
                for x in 0..side {
                    tmp[y * side + x] = k
                        .iter()
                        .enumerate()
                        .map(|(i, w)| w * src[y * side + (x + i).saturating_sub(r).min(side - 1)])
                        .sum();
                }
            }
            let dst = &mut out.view_mut(view)[c * side * side..(c + 1) * side * side];
            for y in rect.0..rect.2 {
                for x in rect.1..rect.3 {
                    dst[y * side + x] = k
                        .iter()
                        .enumerate()
                        .map(|(i, w)| w * tmp[(y + i).saturating_sub(r).min(side - 1) * side + x])
                        .sum();
                }
            }
        }
        out
    }

    #[test]
    fn images_with_bad_sides_are_rejected() {
        assert!(matches!(
            MultiViewImage::zeros(3, 60),
            Err(CoreError::ImageSide { side: 60 })
        ));
        assert!(matches!(
            MultiViewImage::from_vec(3, 64, vec![0.0; 10]),
            Err(CoreError::Shape { .. })
        ));
    }

    #[test]
    fn mask_view_fills_one_view_only() {
        let mut img = noise_image(3, 32, 1);
        let before = img.clone();
        img.mask_view(1, MaskFill::Mean([0.1, 0.2, 0.3]))
            .expect("view exists");
        assert_eq!(img.view(0), before.view(0));
        assert_eq!(img.view(2), before.view(2));
        let plane = 32 * 32;
        assert!(img.view(1)[..plane].iter().all(|&v| v == 0.1));
        assert!(img.view(1)[2 * plane..].iter().all(|&v| v == 0.3));
        assert!(img.mask_view(3, MaskFill::Zero).is_err());
    }

    #[test]
    fn blur_changes_the_region_of_a_textured_image() {
        let mut img = noise_image(1, 64, 7);
        let before = img.clone();
        let cand = CandidateSet::new(2, 2).expect("valid").as_slice()[27];
        img.apply(&Intervention::BlurRegion {
            view: 0,
            candidate: cand,
            sigma: 4.0,
        })
        .expect("ok");
        assert_ne!(img, before);
    }

    proptest! {
        #[test]
        fn blur_leaves_pixels_outside_the_region_bit_identical(
            seed in any::<u64>(), cand in 0usize..64, view in 0usize..3, sigma in 0.0f32..6.0,
        ) {
            let mut img = noise_image(3, 64, seed);
            let before = img.clone();
            let c = CandidateSet::new(2, 2).expect("valid").as_slice()[cand];
            let (y0, x0, y1, x1) = c.pixels(4);
            img.blur_region(view, (y0, x0, y1, x1), sigma).expect("inside");
            for v in 0..3 {
                for ch in 0..3 {
                    for y in 0..64 {
                        for x in 0..64 {
                            let i = ch * 64 * 64 + y * 64 + x;
                            let inside = v == view && (y0..y1).contains(&y) && (x0..x1).contains(&x);
                            if !inside {
                                prop_assert_eq!(img.view(v)[i].to_bits(), before.view(v)[i].to_bits());
                            }
                        }
                    }
                }
            }
        }

        #[test]
        fn blur_matches_the_whole_view_reference(seed in any::<u64>(), cand in 0usize..225, sigma in 0.1f32..5.0) {
            let img = noise_image(2, 32, seed);
            let c = CandidateSet::new(2, 1).expect("valid").as_slice()[cand];
            let rect = c.pixels(2);
            let mut fast = img.clone();
            fast.blur_region(1, rect, sigma).expect("inside");
            let slow = blur_reference(&img, 1, rect, sigma);
            for (a, b) in fast.as_slice().iter().zip(slow.as_slice()) {
                prop_assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }

        #[test]
        fn blur_tends_to_identity_as_sigma_goes_to_zero(seed in any::<u64>(), cand in 0usize..64) {
            let img = noise_image(1, 64, seed);
            let c = CandidateSet::new(2, 2).expect("valid").as_slice()[cand];
            let mut prev = f32::INFINITY;
            for sigma in [1.0f32, 0.5, 0.25, 0.1, 0.0] {
                let mut out = img.clone();
                out.blur_region(0, c.pixels(4), sigma).expect("inside");
                let diff = out.as_slice().iter().zip(img.as_slice()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                prop_assert!(diff <= prev + 1e-6);
                prev = diff;
            }
            prop_assert!(prev < 1e-6);
        }

        #[test]
        fn gaussian_kernel_sums_to_one(sigma in 0.0f32..10.0) {
            let k = gaussian_kernel(sigma);
            prop_assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            prop_assert!(k.iter().all(|&v| v >= 0.0));
        }
    }
}
