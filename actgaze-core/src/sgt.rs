//! The Ground-Truth Alignment Score `S_GT` (eq. 5 of the paper) and the conversion
//! of ground-truth boxes into binary patch masks.
//!
//! `S_GT(Z) = 1/N sum_t sum_v sum_p z_{t,v,p} m_{t,v,p}`: the mean probability mass that the
//! normalized maps `z_t` put on the annotated task-relevant patches `m_t`.

use crate::error::{CoreError, Result};
use crate::grid::{GRID, PATCHES_PER_VIEW, PatchGrid};

/// An axis-aligned box in pixel coordinates of one view: `x0 <= x < x1`, `y0 <= y < y1`, with
/// real-valued (sub-pixel) bounds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PixelBox {
    /// Left edge.
    pub x0: f32,
    /// Top edge.
    pub y0: f32,
    /// Right edge (exclusive).
    pub x1: f32,
    /// Bottom edge (exclusive).
    pub y1: f32,
}

impl PixelBox {
    /// Area in square pixels (0 for an empty box).
    pub fn area(&self) -> f32 {
        (self.x1 - self.x0).max(0.0) * (self.y1 - self.y0).max(0.0)
    }

    /// The box clipped to `[0, side)`; `None` when nothing is left.
    pub fn clip(&self, side: f32) -> Option<PixelBox> {
        let b = PixelBox {
            x0: self.x0.clamp(0.0, side),
            y0: self.y0.clamp(0.0, side),
            x1: self.x1.clamp(0.0, side),
            y1: self.y1.clamp(0.0, side),
        };
        (b.area() > 0.0).then_some(b)
    }
}

/// Minimum fraction of a patch that a box must cover for the patch to count as relevant.
pub const MIN_PATCH_COVERAGE: f32 = 0.25;

/// The relevant-patch mask `[256]` of one view for the boxes visible in it: a patch is relevant
/// when one box covers at least `min_coverage` of its area, and the patch holding a box's centre
/// always is. Boxes are clipped to the image first; a box entirely outside adds nothing.
pub fn boxes_to_patch_mask(boxes: &[PixelBox], grid: PatchGrid, min_coverage: f32) -> Vec<bool> {
    let mut mask = vec![false; PATCHES_PER_VIEW];
    let side = grid.side() as f32;
    let p = grid.patch_side() as f32;
    for b in boxes.iter().filter_map(|b| b.clip(side)) {
        for row in 0..GRID {
            for col in 0..GRID {
                let (px0, py0) = (col as f32 * p, row as f32 * p);
                let ix = (b.x1.min(px0 + p) - b.x0.max(px0)).max(0.0);
                let iy = (b.y1.min(py0 + p) - b.y0.max(py0)).max(0.0);
                if ix * iy >= min_coverage * p * p {
                    mask[row * GRID + col] = true;
                }
            }
        }
        let cx = ((b.x0 + b.x1) * 0.5 / p).floor() as usize;
        let cy = ((b.y0 + b.y1) * 0.5 / p).floor() as usize;
        mask[cy.min(GRID - 1) * GRID + cx.min(GRID - 1)] = true;
    }
    mask
}

/// `sum_{v,p} z_{v,p} m_{v,p}` for one frame.
///
/// # Errors
/// [`CoreError::Shape`] when the map and mask lengths differ.
pub fn frame_alignment(map: &[f32], mask: &[bool]) -> Result<f32> {
    if map.len() != mask.len() {
        return Err(CoreError::shape("S_GT mask", map.len(), mask.len()));
    }
    Ok(map
        .iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(z, _)| *z as f64)
        .sum::<f64>() as f32)
}

/// `S_GT` over a sequence of normalized maps `z_t` `[views * 256]` and masks `m_t`.
///
/// # Errors
/// [`CoreError::Shape`] when the sequences differ in length, are empty, or a frame's map and mask
/// differ in length.
pub fn s_gt<M: AsRef<[f32]>, K: AsRef<[bool]>>(maps: &[M], masks: &[K]) -> Result<f32> {
    if maps.len() != masks.len() || maps.is_empty() {
        return Err(CoreError::shape("S_GT frames", maps.len(), masks.len()));
    }
    let mut total = 0.0f64;
    for (z, m) in maps.iter().zip(masks) {
        total += frame_alignment(z.as_ref(), m.as_ref())? as f64;
    }
    Ok((total / maps.len() as f64) as f32)
}

/// The chance level: `S_GT` of the uniform map over all patches of all views, i.e. the mean
/// fraction of relevant patches. Every S_GT table prints it beside the methods.
///
/// # Errors
/// As [`s_gt`].
pub fn chance_level<K: AsRef<[bool]>>(masks: &[K]) -> Result<f32> {
    let maps: Vec<Vec<f32>> = masks
        .iter()
        .map(|m| vec![1.0 / m.as_ref().len().max(1) as f32; m.as_ref().len()])
        .collect();
    s_gt(&maps, masks)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relevance_norm::{normalize_joint, softmax};
    use proptest::collection::vec;
    use proptest::prelude::*;

    #[test]
    fn a_box_covering_a_quarter_of_a_patch_counts_and_less_does_not() {
        let grid = PatchGrid::new(64).expect("valid");
        // Patch (0, 0) spans 0..4 x 0..4: a 2x2 box in its corner covers exactly 25%.
        let quarter = PixelBox {
            x0: 6.0,
            y0: 6.0,
            x1: 8.0,
            y1: 8.0,
        };
        let m = boxes_to_patch_mask(&[quarter], grid, MIN_PATCH_COVERAGE);
        assert!(m[16 + 1], "centre patch (1,1)");
        let small = PixelBox {
            x0: 3.0,
            y0: 3.0,
            x1: 4.5,
            y1: 4.5,
        };
        let m = boxes_to_patch_mask(&[small], grid, MIN_PATCH_COVERAGE);
        // Centre (3.75, 3.75) lies in patch (0, 0); patch (1, 1) is covered 0.25/16 only.
        assert!(m[0] && !m[17]);
        assert_eq!(m.iter().filter(|&&v| v).count(), 1);
    }

    #[test]
    fn boxes_outside_the_image_give_an_empty_mask() {
        let grid = PatchGrid::new(64).expect("valid");
        let out = PixelBox {
            x0: 70.0,
            y0: 0.0,
            x1: 80.0,
            y1: 10.0,
        };
        assert!(
            boxes_to_patch_mask(&[out], grid, MIN_PATCH_COVERAGE)
                .iter()
                .all(|&v| !v)
        );
    }

    #[test]
    fn s_gt_of_a_hand_computed_example() {
        let mut z = vec![0.0; 512];
        z[3] = 0.6;
        z[300] = 0.4;
        let mut m = vec![false; 512];
        m[3] = true;
        assert!((s_gt(&[z], &[m]).expect("shapes") - 0.6).abs() < 1e-6);
    }

    fn mask_strategy() -> impl Strategy<Value = Vec<bool>> {
        vec(any::<bool>(), 3 * 256).prop_filter("non-empty and not full", |m| {
            m.iter().any(|&v| v) && m.iter().any(|&v| !v)
        })
    }

    proptest! {
        #[test]
        fn s_gt_lies_in_the_unit_interval(logits in vec(-10.0f32..10.0, 768), mask in mask_strategy()) {
            let z = softmax(&logits);
            let s = s_gt(&[z], &[mask]).expect("shapes");
            prop_assert!((0.0..=1.0 + 1e-5).contains(&s));
        }

        #[test]
        fn s_gt_is_one_inside_and_zero_outside(weights in vec(0.01f32..1.0, 768), mask in mask_strategy()) {
            let inside: Vec<f32> = weights.iter().zip(&mask).map(|(w, m)| if *m { *w } else { 0.0 }).collect();
            let outside: Vec<f32> = weights.iter().zip(&mask).map(|(w, m)| if *m { 0.0 } else { *w }).collect();
            let inside = normalize_joint(&inside, &[true; 3]).expect("shape");
            let outside = normalize_joint(&outside, &[true; 3]).expect("shape");
            prop_assert!((s_gt(&[inside], std::slice::from_ref(&mask)).expect("shapes") - 1.0).abs() < 1e-5);
            prop_assert!(s_gt(&[outside], &[mask]).expect("shapes").abs() < 1e-6);
        }

        #[test]
        fn the_uniform_map_scores_the_mask_fraction(masks in vec(mask_strategy(), 1..5)) {
            let frac: f32 = masks.iter().map(|m| m.iter().filter(|&&v| v).count() as f32 / 768.0).sum::<f32>() / masks.len() as f32;
            prop_assert!((chance_level(&masks).expect("shapes") - frac).abs() < 1e-5);
        }

        #[test]
        fn every_visible_box_marks_its_centre_patch(x in 0.0f32..60.0, y in 0.0f32..60.0, w in 0.1f32..20.0, h in 0.1f32..20.0) {
            let grid = PatchGrid::new(64).expect("valid");
            let b = PixelBox { x0: x, y0: y, x1: (x + w).min(64.0), y1: (y + h).min(64.0) };
            let m = boxes_to_patch_mask(&[b], grid, MIN_PATCH_COVERAGE);
            let (cx, cy) = ((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0);
            prop_assert!(m[(cy / 4.0) as usize * 16 + (cx / 4.0) as usize]);
        }
    }
}
