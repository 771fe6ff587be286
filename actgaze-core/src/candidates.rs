//! Candidate regions for patch-level interventions: square blocks of patches on the 16x16 grid.
//!
//! The default is the paper's 2x2 block with stride 2 (64 candidates per view); stride 1 gives the
//! 225 overlapping blocks. Each Stage II step samples K distinct candidates per view.

use rand::Rng;
use rand::seq::index::sample;

use crate::error::{CoreError, Result};
use crate::grid::{GRID, PATCHES_PER_VIEW};

/// One candidate block: its top-left patch and its side in patches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Candidate {
    /// Top patch row.
    pub row: usize,
    /// Left patch column.
    pub col: usize,
    /// Block side in patches.
    pub block: usize,
}

impl Candidate {
    /// The within-view patch indices (`row * 16 + col`) the block covers, row-major.
    pub fn patches(&self) -> impl Iterator<Item = usize> + '_ {
        (self.row..self.row + self.block)
            .flat_map(move |r| (self.col..self.col + self.block).map(move |c| r * GRID + c))
    }

    /// The pixel rectangle `(y0, x0, y1, x1)` (exclusive ends) for a patch side of `patch` pixels.
    pub fn pixels(&self, patch: usize) -> (usize, usize, usize, usize) {
        (
            self.row * patch,
            self.col * patch,
            (self.row + self.block) * patch,
            (self.col + self.block) * patch,
        )
    }
}

/// The set of candidate blocks of one view (the same for every view).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CandidateSet {
    block: usize,
    stride: usize,
    candidates: Vec<Candidate>,
}

impl CandidateSet {
    /// All `block`x`block` blocks at `stride` that fit inside the 16x16 grid.
    ///
    /// # Errors
    /// [`CoreError::Config`] when `block` is 0 or larger than 16, or `stride` is 0.
    pub fn new(block: usize, stride: usize) -> Result<Self> {
        if block == 0 || block > GRID {
            return Err(CoreError::config(
                "gaze.block",
                format!("{block} must be in 1..=16"),
            ));
        }
        if stride == 0 {
            return Err(CoreError::config("gaze.stride", "must be at least 1"));
        }
        let starts: Vec<usize> = (0..=GRID - block).step_by(stride).collect();
        let candidates = starts
            .iter()
            .flat_map(|&row| starts.iter().map(move |&col| Candidate { row, col, block }))
            .collect();
        Ok(CandidateSet {
            block,
            stride,
            candidates,
        })
    }

    /// Number of candidates per view.
    pub fn len(&self) -> usize {
        self.candidates.len()
    }

    /// Whether the set is empty (never, for a valid set).
    pub fn is_empty(&self) -> bool {
        self.candidates.is_empty()
    }

    /// Block side in patches.
    pub fn block(&self) -> usize {
        self.block
    }

    /// Stride in patches.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Candidate `i`.
    pub fn get(&self, i: usize) -> Option<&Candidate> {
        self.candidates.get(i)
    }

    /// All candidates.
    pub fn as_slice(&self) -> &[Candidate] {
        &self.candidates
    }

    /// `k` distinct candidate indices drawn uniformly without replacement.
    ///
    /// # Errors
    /// [`CoreError::TooManyCandidates`] when `k` exceeds the set.
    pub fn sample(&self, k: usize, rng: &mut impl Rng) -> Result<Vec<usize>> {
        if k > self.len() {
            return Err(CoreError::TooManyCandidates {
                k,
                available: self.len(),
            });
        }
        Ok(sample(rng, self.len(), k).into_vec())
    }

    /// A `[256]` 0/1 mask of the patches of candidate `i` (convenience for tests and tensors).
    pub fn patch_mask(&self, i: usize) -> Vec<f32> {
        let mut mask = vec![0.0; PATCHES_PER_VIEW];
        if let Some(c) = self.get(i) {
            for p in c.patches() {
                mask[p] = 1.0;
            }
        }
        mask
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::collections::HashSet;

    #[test]
    fn default_and_overlapping_sets_have_the_papers_sizes() {
        assert_eq!(CandidateSet::new(2, 2).map(|s| s.len()).ok(), Some(64));
        assert_eq!(CandidateSet::new(2, 1).map(|s| s.len()).ok(), Some(225));
    }

    #[test]
    fn stride_two_blocks_tile_the_grid_exactly_once() {
        let set = CandidateSet::new(2, 2).expect("valid");
        let mut count = vec![0; PATCHES_PER_VIEW];
        for c in set.as_slice() {
            for p in c.patches() {
                count[p] += 1;
            }
        }
        assert!(count.iter().all(|&n| n == 1));
    }

    #[test]
    fn too_many_candidates_is_an_error() {
        let set = CandidateSet::new(2, 2).expect("valid");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let err = set.sample(100, &mut rng).expect_err("K=100 > 64");
        assert!(err.to_string().contains("K = 100"), "{err}");
    }

    proptest! {
        #[test]
        fn sampling_is_distinct_seeded_and_in_range(k in 0usize..=64, seed in any::<u64>()) {
            let set = CandidateSet::new(2, 2).expect("valid");
            let a = set.sample(k, &mut ChaCha8Rng::seed_from_u64(seed)).expect("k <= 64");
            let b = set.sample(k, &mut ChaCha8Rng::seed_from_u64(seed)).expect("k <= 64");
            prop_assert_eq!(&a, &b);
            prop_assert_eq!(a.iter().collect::<HashSet<_>>().len(), k);
            prop_assert!(a.iter().all(|&i| i < 64));
        }

        #[test]
        fn every_block_stays_inside_the_grid(block in 1usize..=16, stride in 1usize..=4) {
            let set = CandidateSet::new(block, stride).expect("valid");
            for c in set.as_slice() {
                prop_assert!(c.row + block <= GRID && c.col + block <= GRID);
                prop_assert_eq!(c.patches().count(), block * block);
            }
        }
    }
}
