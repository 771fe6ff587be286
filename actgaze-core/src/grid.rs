//! The 16x16 patch grid of every camera view and the view-major patch index.
//!
//! Vision tokens, gaze logits and attention maps are laid out `[views * 256]` with
//! index `v * 256 + row * 16 + col`.

use crate::error::{CoreError, Result};

/// Patches per side of every view: the grid is always 16x16.
pub const GRID: usize = 16;
/// Patches per view (`GRID * GRID`).
pub const PATCHES_PER_VIEW: usize = GRID * GRID;

/// The patch grid over an image of side `side` pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PatchGrid {
    side: usize,
}

/// One patch addressed by view, row and column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PatchIndex {
    /// Camera view.
    pub view: usize,
    /// Patch row, `0..16`.
    pub row: usize,
    /// Patch column, `0..16`.
    pub col: usize,
}

impl PatchIndex {
    /// The view-major flat index `view * 256 + row * 16 + col`.
    pub fn flat(self) -> usize {
        self.view * PATCHES_PER_VIEW + self.row * GRID + self.col
    }

    /// The inverse of [`PatchIndex::flat`].
    pub fn from_flat(index: usize) -> Self {
        let view = index / PATCHES_PER_VIEW;
        let within = index % PATCHES_PER_VIEW;
        PatchIndex {
            view,
            row: within / GRID,
            col: within % GRID,
        }
    }
}

impl PatchGrid {
    /// The grid over a square image of `side` pixels.
    ///
    /// # Errors
    /// [`CoreError::ImageSide`] unless `side` is a positive multiple of 16.
    pub fn new(side: usize) -> Result<Self> {
        if side == 0 || !side.is_multiple_of(GRID) {
            return Err(CoreError::ImageSide { side });
        }
        Ok(PatchGrid { side })
    }

    /// Image side in pixels.
    pub fn side(&self) -> usize {
        self.side
    }

    /// Patch side in pixels (`side / 16`).
    pub fn patch_side(&self) -> usize {
        self.side / GRID
    }

    /// The pixel rectangle `(y0, x0, y1, x1)` (exclusive ends) of patch `(row, col)`.
    pub fn patch_pixels(&self, row: usize, col: usize) -> (usize, usize, usize, usize) {
        let p = self.patch_side();
        (row * p, col * p, (row + 1) * p, (col + 1) * p)
    }

    /// The patch `(row, col)` that holds pixel `(y, x)`; `None` outside the image.
    pub fn patch_of_pixel(&self, y: usize, x: usize) -> Option<(usize, usize)> {
        (y < self.side && x < self.side).then(|| (y / self.patch_side(), x / self.patch_side()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn rejects_sides_that_are_not_multiples_of_16() {
        for side in [0, 15, 60, 100] {
            assert!(
                matches!(PatchGrid::new(side), Err(CoreError::ImageSide { .. })),
                "{side}"
            );
        }
        assert_eq!(PatchGrid::new(64).map(|g| g.patch_side()).ok(), Some(4));
        assert_eq!(PatchGrid::new(224).map(|g| g.patch_side()).ok(), Some(14));
    }

    #[test]
    fn flat_index_is_view_major() {
        assert_eq!(
            PatchIndex {
                view: 2,
                row: 3,
                col: 5
            }
            .flat(),
            2 * 256 + 3 * 16 + 5
        );
    }

    proptest! {
        #[test]
        fn patch_index_round_trips(view in 0usize..8, row in 0usize..16, col in 0usize..16) {
            let p = PatchIndex { view, row, col };
            prop_assert_eq!(PatchIndex::from_flat(p.flat()), p);
        }

        #[test]
        fn flat_round_trips(i in 0usize..(8 * 256)) {
            prop_assert_eq!(PatchIndex::from_flat(i).flat(), i);
        }

        #[test]
        fn every_pixel_lies_in_its_patch(k in 1usize..8, y in 0usize..128, x in 0usize..128) {
            let g = PatchGrid::new(16 * k).expect("multiple of 16");
            prop_assume!(y < g.side() && x < g.side());
            let (r, c) = g.patch_of_pixel(y, x).expect("inside");
            let (y0, x0, y1, x1) = g.patch_pixels(r, c);
            prop_assert!(y0 <= y && y < y1 && x0 <= x && x < x1);
        }
    }
}
