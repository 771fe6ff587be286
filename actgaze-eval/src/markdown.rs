//! Markdown tables for the reports: a [`Table`] is a header, an alignment per column and rows of
//! cells, rendered as GitHub-flavoured Markdown (`| a | b |`, then `|---|---|`). A row shorter
//! than the header leaves its last columns blank (`| |`); an empty cell given renders as `|  |`.
//!
//! ```
//! use actgaze_eval::markdown::{Align, Table};
//! let mut t = Table::new(["method", "success"]).align(1, Align::Right);
//! t.row(["base", "17/50"]).row(["ActGaze"]);
//! assert_eq!(
//!     t.to_string(),
//!     "| method | success |\n|---|--:|\n| base | 17/50 |\n| ActGaze | |\n"
//! );
//! ```

use std::fmt;

/// How a column's cells are aligned (the separator row's colons).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Align {
    /// The renderer's default (`---`), left in practice.
    #[default]
    Default,
    /// Left (`:--`).
    Left,
    /// Centred (`:-:`).
    Center,
    /// Right (`--:`), for numbers.
    Right,
}

impl Align {
    fn separator(self) -> &'static str {
        match self {
            Align::Default => "---",
            Align::Left => ":--",
            Align::Center => ":-:",
            Align::Right => "--:",
        }
    }
}

/// A Markdown table (see the module docs); `Display` renders it, each line ending in `\n`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Table {
    header: Vec<String>,
    align: Vec<Align>,
    /// The rows' cells as given (a short row is padded when rendered).
    rows: Vec<Vec<String>>,
}

impl Table {
    /// A table with these column headings, every column [`Align::Default`].
    pub fn new<S: Into<String>>(header: impl IntoIterator<Item = S>) -> Self {
        let header: Vec<String> = header.into_iter().map(Into::into).collect();
        Table {
            align: vec![Align::Default; header.len()],
            header,
            rows: Vec::new(),
        }
    }

    /// Column `column` aligned `align` (a column past the header is ignored).
    pub fn align(mut self, column: usize, align: Align) -> Self {
        if let Some(a) = self.align.get_mut(column) {
            *a = align;
        }
        self
    }

    /// Appends a row; the columns a shorter row leaves out render blank.
    pub fn row<S: Into<String>>(&mut self, cells: impl IntoIterator<Item = S>) -> &mut Self {
        self.rows.push(cells.into_iter().map(Into::into).collect());
        self
    }

    /// The number of rows (the header and separator not counted).
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the table has no rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

/// One line: every cell as `| cell `, then a blank `| ` for each of the `columns` left out.
fn line(f: &mut fmt::Formatter<'_>, cells: &[String], columns: usize) -> fmt::Result {
    f.write_str("|")?;
    for c in cells {
        write!(f, " {c} |")?;
    }
    for _ in cells.len()..columns {
        f.write_str(" |")?;
    }
    f.write_str("\n")
}

impl fmt::Display for Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let columns = self.header.len();
        line(f, &self.header, columns)?;
        f.write_str("|")?;
        for a in &self.align {
            write!(f, "{}|", a.separator())?;
        }
        f.write_str("\n")?;
        for row in &self.rows {
            line(f, row, columns)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_separator_and_rows_render_as_markdown() {
        let mut t = Table::new(["a", "b", "c"]).align(2, Align::Center);
        assert!(t.is_empty());
        t.row(["1", "2", "3"]).row(["x"]).row(["", "y", ""]);
        assert_eq!(t.len(), 3);
        assert_eq!(
            t.to_string(),
            "| a | b | c |\n|---|---|:-:|\n| 1 | 2 | 3 |\n| x | | |\n|  | y |  |\n"
        );
    }

    #[test]
    fn alignment_past_the_header_is_ignored_and_left_is_explicit() {
        let t = Table::new(["n"])
            .align(0, Align::Left)
            .align(5, Align::Right);
        assert_eq!(t.to_string(), "| n |\n|:--|\n");
    }
}
