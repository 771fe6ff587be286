//! [`Rows`]: the per-frame state or action vectors of an episode, all of one width.

use std::ops::{Index, IndexMut};

use crate::error::{Result, SimError};

/// Float vectors of one width, one per frame: `[T, width]`, stored row-major.
///
/// The simulator records 5-wide rows ([`crate::STATE_DIM`], [`crate::ACTION_DIM`]); a dataset
/// read from elsewhere (a LeRobot dataset) has its robot's widths. `rows[t]` is row `t`.
#[derive(Debug, Clone, PartialEq)]
pub struct Rows {
    width: usize,
    values: Vec<f32>,
}

impl Rows {
    /// No rows, of `width` values each.
    ///
    /// # Panics
    /// When `width` is 0 (an invariant: callers take the width from a checked shape).
    pub fn new(width: usize) -> Rows {
        assert!(width > 0, "a row holds at least one value");
        Rows {
            width,
            values: Vec::new(),
        }
    }

    /// The rows of row-major `values`, `width` each.
    ///
    /// # Errors
    /// [`SimError::InvalidArgument`] when `width` is 0 or does not divide `values.len()`.
    pub fn from_flat(width: usize, values: Vec<f32>) -> Result<Rows> {
        if width == 0 || !values.len().is_multiple_of(width) {
            return Err(SimError::invalid(
                "rows",
                format!(
                    "{} values are no whole number of rows of {width}",
                    values.len()
                ),
            ));
        }
        Ok(Rows { width, values })
    }

    /// The rows of fixed-width arrays (the simulator's states and actions).
    pub fn from_arrays<const N: usize>(rows: &[[f32; N]]) -> Rows {
        let mut out = Rows::new(N);
        out.values = rows.iter().flatten().copied().collect();
        out
    }

    /// Values per row.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.values.len() / self.width
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Appends `row`.
    ///
    /// # Panics
    /// When `row` is not [`Rows::width`] long.
    pub fn push(&mut self, row: &[f32]) {
        assert_eq!(row.len(), self.width, "a row of the rows' width");
        self.values.extend_from_slice(row);
    }

    /// Row `t`, or `None` past the end.
    pub fn get(&self, t: usize) -> Option<&[f32]> {
        self.values.get(t * self.width..(t + 1) * self.width)
    }

    /// The rows in order.
    pub fn iter(&self) -> std::slice::ChunksExact<'_, f32> {
        self.values.chunks_exact(self.width)
    }

    /// All values, row-major `[T * width]`.
    pub fn as_flat(&self) -> &[f32] {
        &self.values
    }
}

impl Index<usize> for Rows {
    type Output = [f32];

    /// Row `t`.
    ///
    /// # Panics
    /// When `t >= len()`.
    fn index(&self, t: usize) -> &[f32] {
        &self.values[t * self.width..(t + 1) * self.width]
    }
}

impl IndexMut<usize> for Rows {
    fn index_mut(&mut self, t: usize) -> &mut [f32] {
        &mut self.values[t * self.width..(t + 1) * self.width]
    }
}

impl<'a> IntoIterator for &'a Rows {
    type Item = &'a [f32];
    type IntoIter = std::slice::ChunksExact<'a, f32>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// Rows equal fixed-width arrays of the same width and values (the simulator's frames).
impl<const N: usize> PartialEq<Vec<[f32; N]>> for Rows {
    fn eq(&self, other: &Vec<[f32; N]>) -> bool {
        self.width == N && self.iter().eq(other.iter().map(<[f32; N]>::as_slice))
    }
}

impl<const N: usize> PartialEq<Rows> for Vec<[f32; N]> {
    fn eq(&self, other: &Rows) -> bool {
        other == self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_index_iterate_and_compare_with_arrays() {
        let arrays = vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let mut rows = Rows::from_arrays(&arrays);
        assert_eq!((rows.width(), rows.len()), (3, 2));
        assert_eq!(&rows[1], &[4.0, 5.0, 6.0]);
        assert_eq!(rows.get(2), None);
        assert_eq!(rows, arrays);
        assert_eq!(arrays, rows);
        rows[0][2] = 9.0;
        assert_ne!(rows, arrays);
        assert_eq!(rows.iter().map(|r| r[2]).collect::<Vec<_>>(), [9.0, 6.0]);
        // Same values, another width: not equal.
        let flat = Rows::from_flat(2, rows.as_flat().to_vec()).expect("6 values in rows of 2");
        assert_eq!(flat.len(), 3);
        assert_ne!(flat, rows);
        assert!(Rows::from_flat(4, vec![0.0; 6]).is_err());
        assert!(Rows::from_flat(0, Vec::new()).is_err());
        let mut pushed = Rows::new(3);
        assert!(pushed.is_empty());
        pushed.push(&[1.0, 2.0, 3.0]);
        assert_eq!(pushed.as_flat(), &[1.0, 2.0, 3.0]);
    }
}
